"""ROS 2 messages of our own that the rig's interface carries (their .msg definitions), beside the
standard ones rosbags knows: run.mcap records them, and with hil.ros2 the bridge publishes them."""

PLANNER_STATUS = "grapple_msgs/msg/PlannerStatus"  # /planner/status: the planner FMU's phase and status each step
PLANNER_STATUS_DEFINITION = """\
std_msgs/Header header
uint8 phase
string phase_name
uint8 mode
uint8 fault
float64 offset
float64 capture_error
uint8 attempt
uint8 abort_reason
bool close_gripper
bool captured
"""
MESSAGES = {PLANNER_STATUS: PLANNER_STATUS_DEFINITION}
