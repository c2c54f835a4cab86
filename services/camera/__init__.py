"""Camera driver: a device, a stream URL, a video file or image folders → JPEG CompressedImage."""
