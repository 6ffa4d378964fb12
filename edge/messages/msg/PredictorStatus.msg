# The predictor's health, once a second. Key: hrc/<cell>/predictor/status (and as JSON from .../health).
std_msgs/Header header        # stamp: when it was made
float32 input_rate_hz         # accepted frames per second, all tracks
float32 predictions_per_s     # published predictions per second, all tracks
float32 target_rate_hz        # configured prediction rate per track
bool keeping_up               # false when the configured rate could not be kept in the last period
float32 latency_p50_ms        # capture time of the newest observed frame -> prediction published
float32 latency_p99_ms
float32 compute_p50_ms        # time spent in the model per batch
uint32 active_tracks
uint64 frames_received
uint64 frames_accepted
uint64 predictions_published
string[] fault_kinds          # counted faults since start, by kind
uint64[] fault_counts
string recording_state        # ok, failed or off
string recording_error        # why it failed (empty while ok)
float64 recording_failed_since  # seconds since the epoch when it failed; NaN while ok
uint64 recording_dropped      # records that could not be written (queue full, failed disk, invalid record)
uint32 publishers             # Zenoh publishers declared now (bounded: one per active track and a few)
uint32 recording_channels     # MCAP channels of the open segment
