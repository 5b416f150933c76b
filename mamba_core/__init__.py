"""The core below the simulator and the application: the configuration (robot, lab and scenario files), the
drivers' specs built from it, and the robot's body geometry. It imports the drivers and the vocabulary only."""
