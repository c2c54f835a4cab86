"""Vision: YOLO detection, image quality, floor accessibility and obstacles (DESIGN §7)."""
