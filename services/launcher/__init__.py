"""``sarbot up`` and ``sarbot demo``: run a whole side (robot, server or both) as processes."""
