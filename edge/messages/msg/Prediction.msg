# K hypotheses of one person's future motion, made from the observed frames up to header.stamp.
# Key: hrc/<cell>/prediction/<track>. Future frame f (0-based) is at header.stamp + (f + 1) * step.
std_msgs/Header header        # stamp: capture time of the newest observed frame used; frame_id: the cell frame
string track_id
string[] joint_names          # J names
builtin_interfaces/Duration step  # time between consecutive future frames
uint32 hypotheses             # K
uint32 horizon                # F
float32[] positions           # K x F x J x 3 metres in the cell frame, row-major; where the safety net moved
                              # the centre, each hypothesis moved with it (centre_share)
float32[] mean                # F x J x 3: the envelope's centre: the mean over the hypotheses, moved toward the
                              # newest observed pose where the model has been further from the truth (below)
float32[] radius90            # F x J: radius around the centre; what it promises is in `envelope`
float32[] centre_share        # F: the model's share of `mean` (and of each hypothesis, unless the cell sets
                              # predictor.safety_net_hypotheses false) at each future frame, learned live
                              # (1: the model's alone; 0: the newest observed pose: standing still)
string model                  # the checkpoint that made it (file name and sha256 prefix)
string envelope               # "joint 0.90 (conformal, adapted online ...)": each true joint position lies
                              # in its ball with probability 0.90 at every future frame; "body 0.90 ...": all
                              # joints of a frame at once; "hypotheses 0.90 ...": uncalibrated, 90% of the
                              # hypotheses (no promise about the truth)
