"""2D LiDAR driver: CARMEN logs, sarbot CSV and BreezySLAM ``.dat`` → LaserScan."""
