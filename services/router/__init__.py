"""The zenoh router of one machine (robot or server)."""
