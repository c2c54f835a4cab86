"""Accuracy evaluations behind ``sarbot eval``: they run the services' algorithms in process
on KITTI and the synthetic site, so no service has to import another (or the simulator)."""
