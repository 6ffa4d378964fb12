# transfusion-edge: the embedded default cell. Works as shipped: an in-process replay publishes a
# shipped real mocap clip at 120 Hz through Zenoh on loopback, and the pipeline consumes it exactly
# as it would a live mocap system. Relative paths are relative to this file.
zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]   # any local Zenoh subscriber can connect here
  connect: []                      # a deployment points this at its router instead
  multicast_scouting: false
  shared_memory: false             # Zenoh's shared-memory transport: its segments outlive the session in /dev/shm
  # config_file: zenoh-secure/predictor.json5   # a Zenoh file (TLS, auth, ACL); the keys set here go over it
  prefix: hrc
  cell: cell1                      # keys: hrc/cell1/skeleton/<track> in, hrc/cell1/prediction/<track> out

source:
  kind: replay                     # zenoh: a live mocap publisher; replay: the embedded demo source
  replay:
    path: ../edge/assets/demo_clips.npz
    subject: S02
    rate_hz: 120                   # the clips are 50 Hz; published at 120 Hz like a mocap system
    speed: 1.0
    loop: true
    tracks: 1

skeleton:
  joint_names: null                # the input's joint names in order; null: the model's own
  mapping: {}                      # input joint name -> model joint name
  up_axis: y
  frame_id: cell

filter:
  motion_model: constant_velocity  # or constant_acceleration
  measurement_std: 0.01            # m
  process_std: 30.0
  gate_sigma: 6.0
  reinit_after: 5
  max_gap_s: 0.5
  track_timeout_s: 3.0
  max_tracks: 16
  evict_silent_s: 0.2              # at max_tracks, a track silent this long without a full window gives way

ingest:                            # bounds on what arrives, checked before anything is decoded
  max_payload_bytes: null          # null: twice the largest honest frame of the configured joints + 1 KiB
  per_track_backlog: 1024          # messages a known track may have queued (~8 s at 120 Hz)
  untrusted_backlog: 4096          # messages all other keys (new people, floods) may have queued together

predictor:
  checkpoint: ../edge/assets/transfusion-cmu.safetensors   # the one-step distilled two-block student (see README)
  # checkpoint: ../edge/assets/transfusion-cmu-4block.safetensors  # four blocks: ~1.5x the call, for one or two
  #                                # people, ADE/FDE 5-6% better on the CMU test subjects (README)
  # checkpoint: ../edge/assets/transfusion-cmu-1block.safetensors  # one block: 0.5-0.7x the call, for more
  #                                # people, ADE/FDE 11-12% worse on the CMU test subjects (README)
  # ddim_steps, sampler, temperature, guidance_scale: default to what the checkpoint records
  hypotheses: 50                   # K futures per prediction
  rate_hz: 10                      # predictions per second per track
  threads: 2
  # adapt_threads: true            # the model process calls with one thread while another load holds a core
  #                                # and that is faster (bench/contention.py); false: always `threads`
  # process: true                  # the model in a process of its own (its own GIL); false: in this one
  # workers: null                  # model processes sharing each call, threads // workers torch threads each;
  #                                # null: min(threads, 2). 1: one process with all `threads` (less memory)
  # backend: auto                  # the network on torch and on ONNX Runtime, the faster measured here serving
  #                                # (ONNX Runtime on AVX2 EPYCs, level on an AVX-512 Xeon); or torch, onnxruntime
  # max_batch_tracks: 8            # tracks per model call when the model is behind (one per model process otherwise)
  envelope: joint                  # radius90 holds each true joint position with the checkpoint's calibrated
                                   # probability (0.9); body: all joints of a frame at once (a larger radius)
  recalibrate: true                # adapt the radius online to the coverage measured in this cell
  recalibration_rate: 0.03         # log-radius step per scored prediction
  safety_net: true                 # the envelope's centre moves toward the last observed pose where the model's
                                   # mean has been further from the truth (a share per future frame, learned live)
  # safety_net_memory: 300         # scored predictions the share remembers
  # anchor_frames: 20              # hypotheses continue from the current pose and velocity over this many frames
  # keep_bones: true               # hypotheses keep the bone lengths of the observed window
  # The checkpoint is swapped without a restart on SIGHUP, when its file is replaced, or on a query on
  # hrc/<cell>/predictor/model. With swap_gate.data set, `trainer compare` must promote it first:
  # swap_gate: {data: [../runs/cell.npz, ../../shared/data/cmu/clips.npz], require: [ADE=1%, FDE=1%]}

recording:
  enabled: true
  folder: ../recordings
  segment_mb: 256
  segment_minutes: 10
  max_total_gb: 50                 # oldest segments deleted past this (null: keep everything)
  # every input frame and filtered frame; every prediction's envelope at every 10th future frame (0.2 s),
  # and 10 of its hypotheses on every 10th prediction (MB per hour per person: bench/recording.py)
  frame_every: 10
  hypotheses: 10
  hypotheses_every: 10
  full_predictions: false          # true: every prediction exactly as published (~1 MB each)
  flush_s: 1.0
  scene: true

log:
  level: info
  status_line: true

view:                              # the live 3D view: person, hypotheses, envelope and status series
  backend: auto                    # rerun when installed (pip install '.[rerun]': a web viewer served at
                                   # http://127.0.0.1:9090), else foxglove (the Foxglove app connects to
                                   # ws://127.0.0.1:8765); none: off
  host: 127.0.0.1                  # foxglove's WebSocket address
  port: 8765
  rerun_port: 9876
  web_port: 9090
  rate_hz: 5                       # scenes per second per person
  hypotheses: 10

ros2:                              # ROS 2 native mode (rmw_zenoh keys and graph tokens); see the README
  enabled: false
  domain_id: 0
  node: transfusion_edge
  per_track_keys: true             # also publish hrc/<cell>/prediction/<track> beside /hrc/<cell>/predictions
