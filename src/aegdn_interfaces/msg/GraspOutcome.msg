# What the simulator measured for one pick.
std_msgs/Header header
bool success              # lifted by at least lift_threshold_m and still held after hold_time_s
string object_name        # the object that was lifted, empty if none
float32 lift_height_m     # height gain of the object above its rest height
float32 lift_threshold_m
float32 hold_time_s
bool in_contact           # object touched both fingers at the end of the hold
float32 finger_width_m    # final opening of the fingers
string message
string target_name        # the object nearest the fingertips when they closed (ground truth), empty if none
