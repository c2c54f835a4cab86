"""What the drivers and the replay share: recordings as timelines, the player, the driver loop,
poses and CARMEN logs as recordings. It sits below both, so no driver imports another or replay."""
