"""Replay: inject a whole recording (KITTI, CARMEN, MCAP, the synthetic site) as the drivers would."""
