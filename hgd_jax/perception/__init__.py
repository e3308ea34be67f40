"""From a camera to the robot: frames, depth views, object registration, grasp files."""
