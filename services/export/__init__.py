"""Export: sarbot recordings as Foxglove MCAP, Rerun .rrd and ROS 2 bags; a live Foxglove server."""
