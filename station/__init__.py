"""The camera-box daemon and its operator CLI (no numpy, OpenCV or scipy here)."""
