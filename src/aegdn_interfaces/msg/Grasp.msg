# One planar grasp detected by AE-GDN.
# Pose axes: z = approach direction into the object, y = the line along which the fingers close,
# origin = the point midway between the fingertips at grasp depth. Frame: the enclosing header's frame_id.
geometry_msgs/Pose pose

float32 opening_width_m   # gripper opening across the grasp, metres
float32 jaw_size_m        # finger width along the jaw edge, metres
float32 quality           # network quality in [0, 1]

# Where the grasp was found in the colour image (original pixels, after undoing crop and resize).
float32 center_x_px       # column
float32 center_y_px       # row
float32 angle_rad         # grasp axis from the image +x axis, counter-clockwise on screen, in [-pi/2, pi/2)
float32 opening_width_px
float32 jaw_size_px
