# One skeleton of one tracked person at one capture time (input, and filtered output).
# Key: hrc/<cell>/skeleton/<track> (input), hrc/<cell>/filtered/<track> (the predictor's filtered frames).
std_msgs/Header header        # stamp: capture time (the mocap system's clock); frame_id: the cell frame
string track_id               # the person's track; equals the last element of the key
string[] joint_names          # J names: the order of positions, valid and variance
float32[] positions           # J x 3 metres, row-major (joint, xyz)
uint8[] valid                 # J flags: 1 measured, 0 missing (the positions of a missing joint are ignored)
float32[] variance            # J position variances in m^2 (per axis); empty when unknown
