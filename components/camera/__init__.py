"""Camera source: frames from the simulator, an OpenCV capture or a folder of images, with the calibration (README.md)."""
