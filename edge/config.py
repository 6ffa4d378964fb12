"""The cell configuration (``configs/cell.yaml``): YAML -> typed dataclasses, validated up front.

Relative paths in the file are relative to the file's own folder; ``shipped:NAME`` names a file shipped with the
package (:data:`edge.files.SHIPPED`). Errors name the file and the key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from edge.model.sampling import BackendName, SamplingOverrides
from edge.typedconfig import ConfigError, ConfigFile, load_yaml, require

KEY_CHUNK = re.compile(r"[A-Za-z0-9_\-]+")  # with fullmatch


@dataclass
class ZenohSection:
    """The session (layered by :mod:`edge.io.zenoh_session`: ``config_file`` first, then the keys set here over
    it) and the key space. A key left null: the file's value, or without a file the cell's default."""

    DEFAULTS: ClassVar[dict] = {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "connect": [],
                                "multicast_scouting": False, "shared_memory": False, "reconnect_s": 0.5}
    mode: Literal["peer", "client", "router"] | None = None  # peer: to peers directly; client: through a router
    listen: list[str] | None = None  # endpoints this session listens on (tcp/0.0.0.0:7447: from other machines)
    connect: list[str] | None = None  # endpoints this session connects to: a Zenoh router, or the mocap's peer
    multicast_scouting: bool | None = None  # find peers by UDP multicast on the local network
    # Zenoh's shared-memory transport (on in Zenoh 1.x by default): off unless set or a config_file decides
    # (Zenoh's default when the file leaves it out); it leaves its segments in /dev/shm after the session
    shared_memory: bool | None = None
    # a lost router (or a peer in connect) is tried again this often until it answers (Zenoh's own: every 1 s,
    # then 2 s, then 4 s); subscribers, publishers, queryables and liveliness tokens return with it
    reconnect_s: float | None = None
    config_file: str | None = None  # a full Zenoh JSON5 configuration (TLS, auth, ACL); the keys above go over it
    prefix: str = "hrc"  # keys: <prefix>/<cell>/skeleton/<track> in, <prefix>/<cell>/prediction/<track> out
    cell: str = "cell1"  # this cell's part of every key, after prefix

    def __post_init__(self):
        for name in ("prefix", "cell"):
            value = getattr(self, name)
            require(all(KEY_CHUNK.fullmatch(c) for c in value.split("/")), name,
                    f"must be '/'-separated chunks of letters, digits, '_' or '-', got {value!r}")
        for name in ("listen", "connect"):
            for e in getattr(self, name) or []:
                require(bool(re.match(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+", e)), name,
                        f"endpoint {e!r} must look like tcp/127.0.0.1:7447")
        require(self.reconnect_s is None or 0.01 <= self.reconnect_s <= 3600, "reconnect_s",
                f"must be in [0.01, 3600] s, got {self.reconnect_s}")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.cell}"

    def cell_keys(self) -> dict:
        """The keys to insert over the Zenoh config file (only those set), or over Zenoh's defaults."""
        keys = {k: getattr(self, k) for k in self.DEFAULTS}
        if not self.config_file:
            keys = {k: self.DEFAULTS[k] if v is None else v for k, v in keys.items()}
        return keys


@dataclass
class ReplaySection:
    """The embedded source: a dataset clip (npz) or a recording (mcap) published through Zenoh in-process.

    The npz-only keys are null unless the file sets them (their npz defaults are in brackets); they are refused
    for a .mcap recording, which replays once what it recorded."""

    path: str = "shipped:demo-clips"  # .npz or .mcap; shipped:demo-clips: the shipped CMU clips (edge/files.py SHIPPED)
    subject: str | None = None  # npz: [the first subject]
    clip: str | None = None  # npz: [every clip of the subject, one after another]
    rate_hz: float | None = None  # npz: publish rate (interpolated) [the clip's own]
    speed: float = 1.0  # playback speed (1.0: as recorded)
    loop: bool | None = None  # npz: [true]
    tracks: int | None = None  # npz: publish this many people (the same clip, shifted in space and time) [1]

    NPZ_ONLY: ClassVar[dict[str, str]] = {  # key -> why a .mcap recording does not use it
        "subject": "a recording has no subjects; it replays what it recorded",
        "clip": "a recording has no clips; it replays what it recorded",
        "rate_hz": "it replays at the recorded rate; use speed",
        "loop": "a recording is replayed once",
        "tracks": "it replays the recorded tracks",
    }

    def __post_init__(self):
        require(self.speed > 0, "speed", f"must be positive, got {self.speed}")
        require(self.tracks is None or self.tracks >= 1, "tracks", "must be at least 1")
        require(self.rate_hz is None or 1 <= self.rate_hz <= 1000, "rate_hz", "must be in 1..1000 Hz")

    @property
    def is_recording(self) -> bool:
        """An edge recording (.mcap) rather than a dataset (.npz)."""
        return Path(self.path).suffix.lower() == ".mcap"


@dataclass
class SourceSection:
    """Where the skeleton frames come from: a mocap system publishing on Zenoh, or the embedded replay."""

    kind: Literal["zenoh", "replay"] = "replay"  # zenoh: a mocap publisher; replay: source.replay, in-process
    replay: ReplaySection = field(default_factory=ReplaySection)


SignedAxis = Literal["x", "y", "z", "-x", "-y", "-z"]  # an axis and its sense (-y: y points down)


@dataclass
class DerivedJoint:
    """A model joint computed from other joints (``skeleton.derived``, a preset's ``derived``): the weighted mean
    of ``mean``, plus ``fraction`` x (``to`` - ``from``) with ``extend`` (:mod:`edge.io.skeletons` checks the names)."""

    mean: dict[str, float] = field(default_factory=dict)  # joint -> weight; the weights sum to 1 (within 1e-6)
    extend: dict[str, str | float] | None = None  # {from: A, to: B, fraction: f}: plus f x (B - A)

    def __post_init__(self):
        total = sum(self.mean.values())
        require(abs(total - 1.0) <= 1e-6, "mean", f"the weights must sum to 1 (within 1e-6), got {total:.9g}")


@dataclass
class SensorToCellSection:
    """The fixed rigid transform from the sensor's frame to the cell frame, ``p_cell = R p + translation``, after
    the units (metres), the handedness and the up-axis turn (``sensor_up_axis`` onto ``up_axis``)."""

    translation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # m, in the cell frame
    # R as a quaternion [qx, qy, qz, qw]: of unit length within 1e-3, normalised
    rotation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])

    def __post_init__(self):
        require(len(self.translation) == 3 and all(abs(x) < 1e6 for x in self.translation), "translation",
                f"must be [x, y, z] in metres, got {self.translation!r}")
        norm = sum(x * x for x in self.rotation) ** 0.5  # NaN fails the comparison below
        require(len(self.rotation) == 4 and abs(norm - 1.0) <= 1e-3, "rotation",
                f"must be a unit quaternion [qx, qy, qz, qw] (length within 1e-3 of 1), got {self.rotation!r}")


@dataclass
class SkeletonSection:
    """The input's skeleton: its joints (a preset's, or listed), how they give the model's, its units and frame
    (turned into the cell frame, in metres, before the filter), and the cell's frame."""

    joint_names: list[str] | None = None  # the input's joints, in order; default: the preset's, else the model's
    mapping: dict[str, str] = field(default_factory=dict)  # input joint name -> model joint name
    # a shipped preset (edge/assets/skeletons/NAME.yaml: h36m17, coco17, azure_kinect32, zed34, zed38,
    # blazepose33, optitrack, xsens_mvn23, vicon_plugin_gait) or a preset file (.yaml, relative to this file):
    # the input's joints, how they give the model's, and the sensor's usual units, up axis and handedness;
    # null: the model's own 17 joints
    preset: str | None = None
    # model joint -> {mean: {joint: weight}, extend: {from: A, to: B, fraction: f}}: the weighted mean (weights
    # summing to 1) plus f x (B - A); a name is an input joint's, else a model joint's; over the preset's
    derived: dict[str, DerivedJoint] = field(default_factory=dict)
    units: Literal["m", "cm", "mm"] | None = None  # the input's length unit; null: the preset's, else m
    # the sensor frame's up axis with its sense (-y: y points down), turned onto up_axis; null: the preset's,
    # else up_axis
    sensor_up_axis: SignedAxis | None = None
    # the sensor frame's; left is made right-handed by negating its first axis (in x, y, z order) that is not
    # the sensor's up axis; null: the preset's, else right
    handedness: Literal["right", "left"] | None = None
    sensor_to_cell: SensorToCellSection = field(default_factory=SensorToCellSection)
    up_axis: Literal["x", "y", "z"] = "y"  # the cell frame's up axis
    frame_id: str = "cell"  # the coordinate frame every published message names (its header's frame_id)
    # the frames' stamps (edge/pipeline/clock.py): sensor: their capture stamps, the clocks synchronised (PTP,
    # chrony); arrival: their arrival time less transport_delay_s, keeping the sensor's spacing
    clock: Literal["sensor", "arrival"] = "sensor"
    # sensor: a track whose clock is further ahead or behind (the least arrival - capture over clock_window_s) has
    # its frames refused (clock_offset); at most filter.future_tolerance_s, well under filter.max_age_s
    max_clock_offset_s: float = 1.0
    transport_delay_s: float = 0.0  # the known least delay from capture to arrival (s)
    clock_window_s: float = 10.0  # arrival time over which each track's least delay is taken

    def __post_init__(self):
        for name, least in (("max_clock_offset_s", 1e-3), ("transport_delay_s", 0.0), ("clock_window_s", 1.0)):
            require(getattr(self, name) >= least, name, f"must be at least {least}, got {getattr(self, name)}")


@dataclass
class FilterSection:
    """Each track's Kalman filter, and the timing and plausibility checks on the frames it is given."""

    # each joint coordinate is a constant-velocity process (position, velocity) or a constant-acceleration one
    motion_model: Literal["constant_velocity", "constant_acceleration"] = "constant_velocity"
    measurement_std: float = 0.01  # the mocap's measurement noise (standard deviation), m per axis
    process_std: float = 30.0  # white-noise acceleration (cv, m/s^2) or jerk (ca, m/s^3) density
    gate_sigma: float = 6.0  # Mahalanobis distance beyond which a joint measurement is an outlier
    reinit_after: int = 5  # consecutive rejections of a joint after which it is re-initialised on its measurement
    max_gap_s: float = 0.5  # a longer gap in a track's capture times resets the track
    track_timeout_s: float = 3.0  # a track with no frame for this long (receive time) expires
    max_tracks: int = 16  # people tracked at once; a further track's frames are refused (see evict_silent_s)
    # with max_tracks reached, a track that never filled a window and has sent nothing for this long
    # (receive time, at the newcomer's arrival) gives its place to a new one: ids that sent a frame or two
    # cannot keep a person out for longer than this
    evict_silent_s: float = 0.2
    future_tolerance_s: float = 1.0  # capture stamps more than this ahead of the local clock are refused
    max_age_s: float = 10.0  # capture stamps more than this behind the local clock are refused
    max_abs_coordinate: float = 50.0  # m; beyond it a coordinate is absurd

    def __post_init__(self):
        for name in ("measurement_std", "process_std", "gate_sigma", "max_gap_s", "track_timeout_s",
                     "evict_silent_s", "future_tolerance_s", "max_age_s", "max_abs_coordinate"):
            require(getattr(self, name) > 0, name, f"must be positive, got {getattr(self, name)}")
        require(self.reinit_after >= 1, "reinit_after", "must be at least 1")
        require(self.max_tracks >= 1, "max_tracks", "must be at least 1")


@dataclass
class SwapGateSection:
    """A hot swap's promotion gate (:mod:`edge.runtime.swap`): ``trainer compare SERVING NEW --data ...`` must promote
    the new checkpoint (none of ``require``'s metrics worse beyond the seed spread and the tolerance on any
    dataset's held-out split). Off while ``data`` is empty."""

    data: list[str] = field(default_factory=list)  # datasets (.npz), relative to the cell YAML
    # METRIC=TOLERANCE: by how much each metric of the new checkpoint may be worse than the serving one's
    require: list[str] = field(default_factory=lambda: ["ADE=1%", "FDE=1%", "ADE-M=1%", "FDE-M=1%"])
    seeds: int = 2  # sampling seeds per checkpoint; differences within their spread are ties
    samples: int = 50  # hypotheses per window in the comparison
    max_windows: int | None = 200  # per dataset (null: all of its test windows)
    timeout_s: float = 1800.0  # a comparison not finished by then refuses the swap

    def __post_init__(self):
        require(self.seeds >= 1 and self.samples >= 2, "seeds", "seeds must be at least 1 and samples at least 2")
        for r in self.require:
            require(bool(re.fullmatch(r"[A-Za-z@.\-]+=\d+(\.\d+)?%?", r)), "require",
                    f"each must look like ADE=1%, got {r!r}")


@dataclass
class PredictorSection(SamplingOverrides):
    """The model and how it serves. The sampling keys (``ddim_steps``, ``sampler``, ``guidance_scale``,
    ``temperature``, ``precision``, ``warm_start_step``, ``anchor_frames``, ``keep_bones``) change what the
    checkpoint records; each null keeps the checkpoint's (or the sampler's default where it records none)."""

    # auto: the network on torch and on ONNX Runtime, the faster measured on this machine serving
    # (edge/model/backend.py); torch or onnxruntime: that one; null: torch
    backend: BackendName | None = "auto"
    # a .safetensors file, or a shipped model by name: shipped:transfusion-cmu (a one-step two-block student),
    # shipped:transfusion-cmu-4block (slower, more accurate), shipped:transfusion-cmu-1block (faster, less
    # accurate), shipped:transfusion-cmu-teacher (the 100-step teacher; edge/files.py SHIPPED)
    checkpoint: str = "shipped:transfusion-cmu"
    hypotheses: int = 50  # futures per prediction (the shipped models are calibrated with 50)
    rate_hz: float = 10.0  # predictions per second per track
    threads: int = 2  # torch threads of the model, all model processes together
    # the model process calls with one thread while another load holds a core and its calls are faster so
    # (edge/runtime/threads.py ThreadTuner); false: always `threads`
    adapt_threads: bool = True
    # the model in a process of its own (edge/runtime/host.py): its own GIL, so the ingest thread's Python never
    # slows a model call; false: in edge-predict's process
    process: bool = True
    # model processes that share each call, `threads` // workers torch threads each (edge/runtime/pool.py ModelPool):
    # the hypotheses (or tracks) of a call are cut between them. null: min(threads, 2). In the pipeline two processes
    # of one thread answered one person sooner than one of two threads (bench/pipeline.py); beside software that
    # holds a core for long, 1 is better (bench/contention.py)
    workers: int | None = None
    # seconds a model process may take to answer a call before it counts as hung: it is killed and started again,
    # and the other processes make its calls meanwhile (edge/runtime/host.py). null: 10 x the p99 of its last
    # calls, at least 1 s
    call_deadline_s: float | None = None
    # tracks per model call when the model is behind (while it keeps up, one per call): a call of 4 tracks
    # costs about what 4 calls of one cost in the network (bench/model_call.py), and saves their Python overhead
    max_batch_tracks: int = 8
    swap_gate: SwapGateSection = field(default_factory=SwapGateSection)
    seed: int | None = None  # the model's random seed (null: a new one at each start)
    envelope: Literal["joint", "body"] = "joint"  # what radius90 promises: each joint inside, or the whole body
    # the probability radius90 promises: one of the levels the checkpoint's calibration holds (trainer calibrate
    # fits 0.9, 0.99 and 0.999; a level it lacks is a configuration error). A planner's choice: a higher level
    # is a larger radius (docs/planning.md#coverage-levels)
    coverage: float = 0.9
    recalibrate: bool = True  # adapt the calibrated radius online to the coverage this cell shows
    recalibration_rate: float = 0.03  # step of the online adaptation (log-radius per scored prediction)
    envelope_scale: float = 1.0  # the calibrated radius at start is multiplied by this (benchmarks: a wrong start)
    # the envelope's centre pulled toward the last observed pose where the model's mean has been further from the
    # truth, by a share per future frame learned from the scored predictions (edge/pipeline/envelope.py)
    safety_net: bool = True
    # the published hypotheses moved toward the last observed pose too, by a share per future frame of their own,
    # learned so that their median is no further from the truth than standing still; false: the model's own
    safety_net_hypotheses: bool = True
    safety_net_memory: int = 300  # scored predictions the share remembers (exponential forgetting)
    # the hypotheses' share: the largest whose median hypothesis's error lies within this fraction of the way
    # from the least error over the shares to standing still's (0: the least; 1: as bad as standing still)
    safety_net_margin: float = 0.25

    @property
    def model_workers(self) -> int:
        """How many model processes share each call (1 in this process when ``process`` is false)."""
        if not self.process:
            return 1
        return self.workers if self.workers is not None else min(self.threads, 2)

    @property
    def worker_threads(self) -> int:
        """Torch threads of each model process (all of ``threads`` in this process when ``process`` is false)."""
        return max(1, self.threads // self.model_workers)

    def __post_init__(self):
        super().__post_init__()
        require(1 <= self.hypotheses <= 1000, "hypotheses", f"must be in 1..1000, got {self.hypotheses}")
        require(0 < self.rate_hz <= 100, "rate_hz", f"must be in (0, 100], got {self.rate_hz}")
        require(self.threads >= 1, "threads", "must be at least 1")
        require(self.workers is None or (isinstance(self.workers, int) and 1 <= self.workers <= self.threads),
                "workers", f"must be null or in 1..threads ({self.threads}), got {self.workers!r}")
        require(self.process or self.workers in (None, 1), "workers",
                f"{self.workers} model processes need process: true")
        require(self.call_deadline_s is None or self.call_deadline_s > 0, "call_deadline_s",
                f"must be null or above 0, got {self.call_deadline_s!r}")
        require(self.max_batch_tracks >= 1, "max_batch_tracks", "must be at least 1")
        require(self.envelope in ("joint", "body"), "envelope", f"must be joint or body, got {self.envelope!r}")
        require(0 < self.coverage < 1, "coverage", f"must be in (0, 1), got {self.coverage!r}")
        require(0 < self.recalibration_rate <= 1, "recalibration_rate", f"must be in (0, 1], got "
                f"{self.recalibration_rate}")
        require(0.05 <= self.envelope_scale <= 20, "envelope_scale", f"must be in [0.05, 20], got {self.envelope_scale}")
        require(isinstance(self.safety_net_memory, int) and 10 <= self.safety_net_memory <= 100_000,
                "safety_net_memory", f"must be an integer in 10..100000, got {self.safety_net_memory!r}")
        require(0 <= self.safety_net_margin <= 1, "safety_net_margin",
                f"must be in [0, 1], got {self.safety_net_margin!r}")


@dataclass
class RecordingSection:
    """The MCAP recording of what arrives and what is published: what it holds, its files, how much is kept.

    Predictions are recorded compact unless ``full_predictions``: each one's envelope (mean, radius) at every
    ``frame_every``-th future frame, and ``hypotheses`` of its hypotheses on every ``hypotheses_every``-th."""

    enabled: bool = True  # record (to MCAP files in folder)
    folder: str = "../recordings"  # where the recordings are written
    segment_mb: float = 256.0  # a new file is started beyond this size, or at segment_minutes
    segment_minutes: float = 10.0  # a new file is started at this age, or beyond segment_mb
    flush_s: float = 1.0  # a killed process loses at most this much
    filtered: bool = True  # record the filtered frames
    prediction_every: int = 1  # record every n-th prediction of a track
    frame_every: int = 10  # of its future frames, every n-th (the message's step says so: step x n)
    hypotheses: int = 10  # hypotheses kept in a compact prediction that keeps any (0: none)
    hypotheses_every: int = 10  # a compact prediction keeps hypotheses on every n-th prediction only
    full_predictions: bool = False  # record predictions as published: every hypothesis and future frame (large)
    max_total_gb: float | None = 50.0  # oldest segments of this folder deleted past this (null: keep everything)
    scene: bool = True  # a thinned foxglove.SceneUpdate channel (skeleton and hypotheses in 3D)
    scene_rate_hz: float = 2.0  # scenes per second per track
    scene_hypotheses: int = 5  # hypotheses drawn in each scene

    def __post_init__(self):
        require(self.segment_mb > 0, "segment_mb", "must be positive")
        require(self.segment_minutes > 0, "segment_minutes", "must be positive")
        require(0 < self.flush_s <= 1.0, "flush_s", "must be in (0, 1] s")
        for name in ("prediction_every", "frame_every", "hypotheses_every"):
            require(getattr(self, name) >= 1, name, "must be at least 1")
        require(self.hypotheses >= 0, "hypotheses", "must be 0 or more")
        require(self.max_total_gb is None or self.max_total_gb > 0, "max_total_gb", "must be positive (or null)")


@dataclass
class IngestSection:
    """Bounds on what arrives over the network, checked before anything is decoded."""

    max_payload_bytes: int | None = None  # larger payloads are refused undecoded; null: derived from the joints
    kept_payload_bytes: int = 4096  # of a refused oversized payload, this much is kept for the rejected record
    backlog: int = 50_000  # messages queued for the ingest thread, all keys together
    per_track_backlog: int = 1024  # of which one known track's key may hold (~8 s at 120 Hz)
    untrusted_backlog: int = 4096  # of which all other keys together may hold (new tracks, floods)

    def __post_init__(self):
        require(self.max_payload_bytes is None or self.max_payload_bytes >= 64, "max_payload_bytes",
                "must be at least 64 (or null: derived from the joints)")
        for name in ("kept_payload_bytes", "backlog", "per_track_backlog", "untrusted_backlog"):
            require(getattr(self, name) >= 1, name, f"must be at least 1, got {getattr(self, name)}")


ROS_NAME = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")  # a fully qualified ROS 2 name (always with fullmatch)


@dataclass
class Ros2BridgeSection:
    """``edge-ros2`` (:mod:`edge.ros2.node`): an rclpy node beside edge-predict, on whatever RMW the ROS 2 system runs,
    with the ``ros2`` section's topics (predictions and status out, SkeletonFrame in), RViz markers, and the Azure
    Kinect ROS driver's body tracking in."""

    node: str = "transfusion_bridge"  # the node's name, in ros2.namespace
    markers_topic: str | None = None  # visualization_msgs/msg/MarkerArray for RViz; null: /<prefix>/<cell>/markers
    marker_hypotheses: int = 5  # hypotheses drawn, each as its skeleton at the last future frame
    marker_horizons_s: list[float] = field(default_factory=lambda: [0.5, 1.0])  # envelope drawn at these times ahead
    marker_capsules_s: list[float] = field(default_factory=lambda: [0.5])  # occupied space drawn at these times ahead
    marker_rate_hz: float = 10.0  # marker arrays per second per track, at most
    # the Azure Kinect ROS driver's visualization_msgs/msg/MarkerArray (body_tracking_data, one marker per joint);
    # needs the cell's skeleton.preset: azure_kinect32; null: not subscribed
    azure_kinect_topic: str | None = None
    azure_kinect_track_prefix: str = "kinect"  # body N of the driver is track <prefix>N

    def __post_init__(self):
        require(bool(re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", self.node)), "node",
                f"must be a ROS 2 node name (a letter, then letters, digits or '_'), got {self.node!r}")
        for name in ("markers_topic", "azure_kinect_topic"):
            value = getattr(self, name)
            require(value is None or bool(ROS_NAME.fullmatch(value)), name,
                    f"must be a fully qualified ROS 2 topic like /body_tracking_data, got {value!r}")
        require(0 <= self.marker_hypotheses <= 100, "marker_hypotheses",
                f"must be in 0..100, got {self.marker_hypotheses}")
        for key in ("marker_horizons_s", "marker_capsules_s"):
            times = getattr(self, key)
            require(len(times) <= 10 and all(0 < h <= 60 for h in times), key,
                    f"must be at most 10 times in (0, 60] s, got {times}")
        require(0 < self.marker_rate_hz <= 100, "marker_rate_hz", f"must be in (0, 100], got {self.marker_rate_hz}")
        require(bool(re.fullmatch(r"[A-Za-z0-9_\-]{1,40}", self.azure_kinect_track_prefix)),
                "azure_kinect_track_prefix", f"must be 1-40 letters, digits, '_' or '-', got "
                f"{self.azure_kinect_track_prefix!r}")


@dataclass
class Ros2Section:
    """ROS 2 native mode (:mod:`edge.io.ros2_keys`): the topics named and announced as rmw_zenoh does. A topic left
    null is ``/<prefix>/<cell>/<predictions|predictor_status|skeletons>``."""

    enabled: bool = False  # publish and subscribe as a ROS 2 node on rmw_zenoh does, beside the Zenoh keys
    domain_id: int = 0  # ROS_DOMAIN_ID of the robot's ROS 2 system
    node: str = "transfusion_edge"  # the node name announced to the ROS 2 graph
    namespace: str = "/"  # the node's namespace
    predictions_topic: str | None = None  # every track's predictions (transfusion_msgs/msg/Prediction)
    status_topic: str | None = None  # transfusion_msgs/msg/PredictorStatus
    skeletons_topic: str | None = None  # a ROS 2 mocap driver's transfusion_msgs/msg/SkeletonFrame, every track
    per_track_keys: bool = True  # also publish on <prefix>/<cell>/prediction/<track>
    bridge: Ros2BridgeSection = field(default_factory=Ros2BridgeSection)

    def __post_init__(self):
        require(0 <= self.domain_id <= 232, "domain_id", f"must be in 0..232 (ROS_DOMAIN_ID), got {self.domain_id}")
        require(bool(re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", self.node)), "node",
                f"must be a ROS 2 node name (a letter, then letters, digits or '_'), got {self.node!r}")
        require(self.namespace == "/" or bool(ROS_NAME.fullmatch(self.namespace)),
                "namespace", f"must be '/' or a ROS 2 namespace like /cell1, got {self.namespace!r}")
        for name in ("predictions_topic", "status_topic", "skeletons_topic"):
            value = getattr(self, name)
            require(value is None or bool(ROS_NAME.fullmatch(value)), name,
                    f"must be a fully qualified ROS 2 topic like /hrc/cell1/predictions, got {value!r}")

    def fill(self, zenoh_section: ZenohSection) -> str | None:
        """Default topics under the key prefix; returns the key to blame if they are not ROS 2 names."""
        for owner, name, leaf in ((self, "predictions_topic", "predictions"),
                                  (self, "status_topic", "predictor_status"), (self, "skeletons_topic", "skeletons"),
                                  (self.bridge, "markers_topic", "markers")):
            if getattr(owner, name) is None:
                topic = f"/{zenoh_section.base}/{leaf}"
                if not ROS_NAME.fullmatch(topic):
                    return name if owner is self else f"bridge.{name}"
                setattr(owner, name, topic)
        return None


@dataclass
class ViewSection:
    """The live 3D view (:mod:`edge.io.view`): ``foxglove`` (a WebSocket for the Foxglove app), ``rerun`` (a
    web viewer served here), ``auto`` (Rerun when its extra is installed, else Foxglove) or ``none``."""

    backend: Literal["none", "auto", "foxglove", "rerun"] = "none"  # auto: rerun if installed, else foxglove
    host: str = "127.0.0.1"  # foxglove: the address its WebSocket listens on
    port: int = 8765  # foxglove: the WebSocket
    rerun_port: int = 9876  # rerun: the port of its gRPC server (0: any free port)
    web_port: int = 9090  # rerun: the port of its web viewer
    rate_hz: float = 5.0  # scenes per second per track
    hypotheses: int = 10  # drawn per scene

    def __post_init__(self):
        for name in ("port", "rerun_port", "web_port"):
            require(0 <= getattr(self, name) <= 65535, name, f"must be in 0..65535, got {getattr(self, name)}")
        require(0 < self.rate_hz <= 60, "rate_hz", f"must be in (0, 60], got {self.rate_hz}")
        require(1 <= self.hypotheses <= 1000, "hypotheses", f"must be in 1..1000, got {self.hypotheses}")


@dataclass
class CapsulesSection:
    """The occupied space each prediction carries (:mod:`edge.pipeline.capsules`, docs/planning.md): a capsule per
    bone, named by its child joint (``LWrist``: the forearm), whose radius is the envelope's plus the limb's own."""

    # bone -> limb radius in metres of the reference body, over the shipped table (docs/planning.md)
    limb_radius: dict[str, float] = field(default_factory=dict)
    default_radius: float = 0.05  # m: the limb radius of a bone neither the table nor limb_radius names
    # bone -> its length in metres in the reference body, over the shipped table
    reference_length: dict[str, float] = field(default_factory=dict)
    # limb radii scaled by the person's bones (the newest observed pose's, summed) over the reference body's
    scale: bool = True
    min_scale: float = 0.7  # the scale is clipped to [min_scale, max_scale]
    max_scale: float = 1.4  # (see min_scale)

    def __post_init__(self):
        for bone, r in self.limb_radius.items():
            require(0 <= r <= 1, f"limb_radius.{bone}", f"must be in [0, 1] m, got {r}")
        for bone, length in self.reference_length.items():
            require(0 < length <= 3, f"reference_length.{bone}", f"must be in (0, 3] m, got {length}")
        require(0 <= self.default_radius <= 1, "default_radius", f"must be in [0, 1] m, got {self.default_radius}")
        require(0 < self.min_scale <= 1 <= self.max_scale <= 10, "min_scale",
                f"need 0 < min_scale <= 1 <= max_scale <= 10, got {self.min_scale}, {self.max_scale}")


@dataclass
class LogSection:
    """What edge-predict logs, and its status: the message on <prefix>/<cell>/predictor/status and the line."""

    level: Literal["debug", "info", "warning", "error"] = "info"  # the lowest level logged
    status_line: bool = True  # a compact live line on stderr
    status_period_s: float = 1.0  # seconds between status messages (and status lines)


@dataclass
class CellConfig(ConfigFile):  # (its shape is that of TrainConfig: both are lists of sections; no shared logic)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    source: SourceSection = field(default_factory=SourceSection)
    skeleton: SkeletonSection = field(default_factory=SkeletonSection)
    filter: FilterSection = field(default_factory=FilterSection)
    ingest: IngestSection = field(default_factory=IngestSection)
    predictor: PredictorSection = field(default_factory=PredictorSection)
    recording: RecordingSection = field(default_factory=RecordingSection)
    log: LogSection = field(default_factory=LogSection)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    view: ViewSection = field(default_factory=ViewSection)
    capsules: CapsulesSection = field(default_factory=CapsulesSection)


def load_config(path: str | Path) -> CellConfig:
    cfg = load_yaml(path, CellConfig)
    cfg.source_file = str(path)
    checks = [("predictor.checkpoint", cfg.predictor.checkpoint)]
    if cfg.zenoh.config_file:
        checks.append(("zenoh.config_file", cfg.zenoh.config_file))
    if cfg.source.kind == "replay":
        checks.append(("source.replay.path", cfg.source.replay.path))
        replay = cfg.source.replay
        if replay.is_recording:
            for key, why in ReplaySection.NPZ_ONLY.items():
                if getattr(replay, key) is not None:
                    raise ConfigError(str(path), f"source.replay.{key}", f"not used for a .mcap recording ({why})")
    if cfg.zenoh.config_file and cfg.source.kind == "replay":
        raise ConfigError(str(path), "source.kind", "the embedded replay opens its own session without credentials, so "
                          "it cannot join a session configured by zenoh.config_file; use source.kind: zenoh and run "
                          "edge-replay --zenoh-config FILE as the publisher")
    bad_topic = cfg.ros2.fill(cfg.zenoh) if cfg.ros2.enabled else None
    if bad_topic:
        raise ConfigError(str(path), f"ros2.{bad_topic}", f"/{cfg.zenoh.base}/... is not a ROS 2 name (letters, "
                          "digits and '_' only, not starting with a digit); set the topic explicitly")
    for key, value in checks:
        if not cfg.resolve(value, key).is_file():
            raise ConfigError(str(path), key, f"file not found: {cfg.resolve(value, key)}")
    return cfg
