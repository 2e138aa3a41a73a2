# One pick the executor tried or refused: the grasp it chose, how far the pick got, what was measured.
std_msgs/Header header        # stamp = the observation's (colour image) stamp; frame of grasp.pose
Grasp grasp                   # the grasp as detected (before the depth offset); all zero when none was chosen
uint32 candidates             # grasps in the observation the choice was made from
bool executed                 # the arm moved towards the grasp
string stage                  # where the pick ended: observe, detect, check, open, pre-grasp, descend, close, lift, outcome, release, done
bool outcome_available        # the robot reported an outcome (the simulator does; a plain arm driver may not)
GraspOutcome outcome
string message                # what happened, with the reason of any refusal or failure
float32 duration_s            # wall time the attempt took
