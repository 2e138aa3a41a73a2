# Every grasp candidate of one frame, best (highest quality) first. header.stamp = the colour image's stamp.
std_msgs/Header header
Grasp[] grasps
