"""LeRobot policies of this plugin."""
