"""The rig interface: the CAN joint protocol (DBC, cantools, python-can), Zenoh pose topics (CDR
encoded ROS 2 messages), and the bus sides of the HIL bridge and of the rig emulator's drives.
Nothing here imports the controller, the plants or the FMU driver."""
