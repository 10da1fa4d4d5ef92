"""Layer detection of thin materials with DenseTact optical tactile fingertips, as a LeRobot plugin."""
