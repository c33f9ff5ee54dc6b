"""Detector training: the Ultralytics dataset builder and the reference recipe (``train-detector``)."""
