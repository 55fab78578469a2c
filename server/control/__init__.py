"""The operator's side of the robot: the control websocket's messages and hub, the robot
drivers, the ground plane that turns a tap on the video into a floor point."""
