# An input message that was refused, exactly as received, with the reason (recorded, and counted in the status).
std_msgs/Header header        # stamp: receive time (the predictor's clock)
string key                    # the Zenoh key it arrived on
string reason                 # fault kind, e.g. malformed, joint_count, nan, out_of_order
string detail                 # what exactly was wrong
uint8[] payload               # the payload bytes as received
