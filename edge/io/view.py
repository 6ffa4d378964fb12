"""Live view: each track's raw and filtered skeleton, a few hypotheses, the envelope and the occupied space's
capsules in 3D, and the status as plottable series, streamed to a viewer while ``edge-predict`` runs (``view`` in
the cell YAML).

Two backends:

- ``foxglove`` (foxglove-sdk, installed with the project): the Foxglove SDK's WebSocket server, which the
  Foxglove app (and Lichtblick) connect to as ROS users do with foxglove_bridge: ``ws://<host>:8765``.
  Scene messages are the SDK's official ``foxglove.SceneUpdate`` (protobuf), the same schema as the
  recording's scene channel, so a live cell and its MCAP look alike in one layout.
- ``rerun`` (``pip install 'transfusion-edge[rerun]'``): Rerun's web viewer served by the edge box itself
  (no account, no internet): open ``http://<host>:9090`` in a browser. Rerun's servers listen on every
  interface (the SDK has no address option): use it on a trusted network.

The stages hand the view what they already have (the ingest its decoded frame, the predictor its result,
the status loop its snapshot); the view keeps only each track's newest raw frame and when it next sends.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
from foxglove.messages import (Color, CylinderPrimitive, Duration, LinePrimitive, LinePrimitiveLineType, Point3, Pose,
                               Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp, Vector3)

from edge.pipeline.capsules import bone_capsules, capsule_poses

log = logging.getLogger(__name__)

RAW, FILTERED, HYPOTHESIS, ENVELOPE = (0.6, 0.6, 0.6, 1.0), (1.0, 1.0, 1.0, 1.0), (1.0, 0.5, 0.0, 0.55), \
    (0.2, 0.6, 1.0, 0.18)
CAPSULE = (0.9, 0.2, 0.3, 0.12)
STATUS_SERIES = ("latency_p50_ms", "latency_p99_ms", "compute_p50_ms", "predictions_per_s", "achieved_rate_hz",
                 "input_rate_hz", "active_tracks")


@dataclass
class SceneState:
    """What one track shows at one moment, in the cell frame."""

    track_id: str
    stamp: float
    filtered: np.ndarray  # [J, 3] newest filtered pose
    raw: np.ndarray | None = None  # [J, 3] newest input frame's measured joints
    raw_valid: np.ndarray | None = None  # [J] bool
    hypotheses: np.ndarray | None = None  # [k, F, J, 3]
    mean: np.ndarray | None = None  # [F, J, 3] the envelope's centre ...
    radius: np.ndarray | None = None  # [F, J] ... and radius
    limb_radius: np.ndarray | None = None  # [J] the occupied space's limb radii: its capsules are drawn


def capsules_at(state: SceneState, parents, rate: float):
    """The occupied space's capsules at 0.5 s (edge.pipeline.capsules) as (one end ``[B, 3]``, the bone
    ``[B, 3]``, radius ``[B]``, rotation of +z onto the bone ``[B, 4]`` xyzw), or None without them."""
    frames = envelope_frames(rate, 0 if state.mean is None else len(state.mean), (0.5,))
    if state.limb_radius is None or state.radius is None or not frames:
        return None
    a, b, r = bone_capsules(state.mean[frames[0]], state.radius[frames[0]], parents, state.limb_radius)
    _, _, q = capsule_poses(a, b)
    return a, b - a, r, q


def envelope_frames(rate: float, horizon: int, seconds=(0.5, 1.0)) -> list[int]:
    return [i for i in (int(round(s * rate)) - 1 for s in seconds) if 0 <= i < horizon]


def end_effectors(parents) -> list[int]:
    """The joints no other joint hangs from (head, hands, feet): where the envelope is drawn."""
    return [j for j in range(len(parents)) if j not in set(parents)]


def scene_update(state: SceneState, parents, frame_id: str, rate: float, lifetime_s: float = 0.5):
    """The official ``foxglove.SceneUpdate`` of one track: raw joints (grey spheres), filtered skeleton
    (white), hypotheses' final poses and root paths (orange), the envelope of the head, hands and feet at
    0.5 and 1 s (translucent blue balls) and, with its limb radii, the occupied space's capsules at 0.5 s (red)."""
    ident = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    child = [j for j, p in enumerate(parents) if p >= 0]
    pairs = [i for j in child for i in (parents[j], j)]

    def color(c):
        return Color(r=c[0], g=c[1], b=c[2], a=c[3])

    def points(xyz):
        return [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in xyz]

    def bones(pose, c, thickness):
        return LinePrimitive(type=LinePrimitiveLineType.LineList, pose=ident, thickness=thickness, points=points(pose),
                             indices=pairs, color=color(c))

    def ball(centre, diameter, c):
        x, y, z = (float(v) for v in centre)
        return SpherePrimitive(pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0)),
                               size=Vector3(x=diameter, y=diameter, z=diameter), color=color(c))

    lines = [bones(state.filtered, FILTERED, 0.02)]
    spheres = []
    if state.raw is not None:
        valid = state.raw_valid if state.raw_valid is not None else np.ones(len(state.raw), bool)
        spheres += [ball(p, 0.04, RAW) for p in state.raw[valid]]
    if state.hypotheses is not None:
        step = max(1, state.hypotheses.shape[1] // 10)
        for h in state.hypotheses:
            lines.append(bones(h[-1], HYPOTHESIS, 0.01))
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=ident, thickness=0.005,
                                       points=points(h[::step, 0]), color=color(HYPOTHESIS)))
    if state.mean is not None and state.radius is not None:
        ends = end_effectors(parents)
        for i in envelope_frames(rate, len(state.mean)):
            spheres += [ball(c, 2.0 * float(r), ENVELOPE) for c, r in zip(state.mean[i, ends], state.radius[i, ends])]
    cylinders = []
    caps = capsules_at(state, parents, rate)
    if caps is not None:
        for a, d, r, q in zip(*caps):
            centre, size = a + d / 2, float(np.linalg.norm(d))
            cylinders.append(CylinderPrimitive(
                pose=Pose(position=Vector3(x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                          orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))),
                size=Vector3(x=2.0 * float(r), y=2.0 * float(r), z=size), bottom_scale=1.0, top_scale=1.0,
                color=color(CAPSULE)))
            spheres += [ball(a, 2.0 * float(r), CAPSULE), ball(a + d, 2.0 * float(r), CAPSULE)]
    life_s, life_ns = divmod(int(lifetime_s * 1e9), 1_000_000_000)
    entity = SceneEntity(timestamp=Timestamp.from_epoch_secs(state.stamp), frame_id=frame_id,
                         id=f"track/{state.track_id}", lifetime=Duration(sec=life_s, nsec=life_ns),
                         lines=lines, spheres=spheres, cylinders=cylinders)
    return SceneUpdate(entities=[entity])


def scene_schema():
    """The recording's scene schema: the Foxglove SDK's own (name, encoding, data)."""
    return SceneUpdate.get_schema()


def status_series(snap: dict) -> dict[str, float]:
    """The status snapshot's plottable numbers (None where nothing was measured yet is left out)."""
    out = {k: float(snap[k]) for k in STATUS_SERIES if isinstance(snap.get(k), (int, float))}
    live = (snap.get("live_scores") or {}).get("last_window") or {}
    for k in ("ade", "zero_velocity_ade", "coverage", "body_coverage", "still_coverage"):
        if isinstance(live.get(k), (int, float)):
            out[f"live_{k}"] = float(live[k])
    mult = (snap.get("envelope") or {}).get("multiplier") or {}
    for h, v in mult.items():
        out[f"envelope_multiplier_{h}"] = float(v)
    for h, v in ((snap.get("envelope") or {}).get("model_share") or {}).items():
        out[f"envelope_model_share_{h}"] = float(v)
    return out


class FoxgloveSink:
    def __init__(self, base: str, host: str, port: int):
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self.context = foxglove.Context()
        self.server = foxglove.start_server(name="transfusion-edge", host=host, port=port, context=self.context)
        self.scene_channel = SceneUpdateChannel(f"/{base}/scene", context=self.context)
        self.status_channel = foxglove.Channel(f"/{base}/status_series", message_encoding="json",
                                               context=self.context)
        self.address = f"ws://{host}:{self.server.port}"

    def wants(self) -> bool:
        return self.scene_channel.has_sinks()

    def scene(self, state: SceneState, parents, frame_id: str, rate: float, now: float) -> None:
        self.scene_channel.log(scene_update(state, parents, frame_id, rate), log_time=int(now * 1e9))

    def status(self, series: dict[str, float], now: float) -> None:
        if self.status_channel.has_sinks():
            self.status_channel.log(series, log_time=int(now * 1e9))

    def close(self) -> None:
        self.server.stop()


class RerunSink:
    def __init__(self, base: str, port: int, web_port: int, parents, up_axis: str = "y"):
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.rec = rr.RecordingStream("transfusion-edge")
        layout = rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="cell", name="cell"),
                                              rrb.TimeSeriesView(origin="status", name="status"),
                                              column_shares=[3, 1]), collapse_panels=True)
        url = rr.serve_grpc(grpc_port=port, recording=self.rec, server_memory_limit="256MiB",
                            default_blueprint=layout)
        up = {"x": rr.ViewCoordinates.RIGHT_HAND_X_UP, "y": rr.ViewCoordinates.RIGHT_HAND_Y_UP,
              "z": rr.ViewCoordinates.RIGHT_HAND_Z_UP}[up_axis]
        self.rec.log("cell", up, static=True)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
        self.grpc_url = url
        self.address = f"http://127.0.0.1:{web_port}/?url={url.replace('+', '%2B')}"
        child = [j for j, p in enumerate(parents) if p >= 0]
        self.pairs = np.array([(parents[j], j) for j in child])
        self.ends = end_effectors(parents)
        log.warning("live view: Rerun's servers listen on every interface (gRPC %s, web %d)", url, web_port)

    def wants(self) -> bool:
        return True

    def scene(self, state: SceneState, parents, frame_id: str, rate: float, now: float) -> None:
        rr, rec, path = self.rr, self.rec, f"cell/{state.track_id}"
        rr.set_time("capture", timestamp=state.stamp, recording=rec)
        rec.log(f"{path}/filtered", rr.LineStrips3D(state.filtered[self.pairs], radii=0.015, colors=[20, 40, 90]))
        if state.raw is not None:
            valid = state.raw_valid if state.raw_valid is not None else slice(None)
            rec.log(f"{path}/raw", rr.Points3D(state.raw[valid], radii=0.025, colors=[120, 120, 120]))
        if state.hypotheses is not None:
            final = state.hypotheses[:, -1][:, self.pairs].reshape(-1, 2, 3)
            rec.log(f"{path}/hypotheses", rr.LineStrips3D(final, radii=0.006, colors=[240, 120, 0, 160]))
        if state.mean is not None and state.radius is not None:
            i = envelope_frames(rate, len(state.mean))
            rec.log(f"{path}/envelope", rr.Ellipsoids3D(centers=state.mean[i][:, self.ends].reshape(-1, 3),
                                                        radii=state.radius[i][:, self.ends].reshape(-1),
                                                        colors=[40, 120, 255, 40], fill_mode="majorwireframe"))
        caps = capsules_at(state, parents, rate)
        if caps is not None:
            a, d, r, q = caps
            rec.log(f"{path}/capsules", rr.Capsules3D(lengths=np.linalg.norm(d, axis=-1), radii=r, translations=a,
                                                      quaternions=q, colors=[230, 50, 80, 30],
                                                      fill_mode="majorwireframe"))

    def status(self, series: dict[str, float], now: float) -> None:
        self.rr.set_time("capture", timestamp=now, recording=self.rec)
        for k, v in series.items():
            self.rec.log(f"status/{k}", self.rr.Scalars(v))

    def close(self) -> None:
        self.rec.flush()


class LiveView:
    """Hands each track's scene to the viewer at most ``rate_hz`` times a second, and the status series."""

    def __init__(self, sink, section, parents, frame_id: str, rate: float, rotation, limbs=None):
        self.sink, self.section, self.parents, self.frame_id, self.rate = sink, section, list(parents), frame_id, rate
        self.rotation, self.limbs = rotation, limbs  # limbs: an edge.pipeline.capsules.LimbModel (capsules drawn)
        self._raw: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._due: dict[str, float] = {}
        self._lock = threading.Lock()
        self.errors = 0

    @classmethod
    def open(cls, cfg, parents, rate: float, rotation, limbs=None) -> LiveView | None:
        """None when ``view.backend`` is ``none``; a missing extra or a port in use is a config error."""
        from edge.typedconfig import ConfigError

        v = cfg.view
        if v.backend == "none":
            return None
        backend = v.backend
        if backend == "auto":
            import importlib.util

            backend = "rerun" if importlib.util.find_spec("rerun") else "foxglove"
        try:
            sink = FoxgloveSink(cfg.zenoh.base, v.host, v.port) if backend == "foxglove" else \
                RerunSink(cfg.zenoh.base, v.rerun_port, v.web_port, parents, cfg.skeleton.up_axis)
        except ImportError as exc:
            raise ConfigError(cfg.source_file, "view.backend", f"{v.backend} is not installed ({exc.name}): pip "
                              "install 'transfusion-edge[rerun]'") from None
        except Exception as exc:  # a port in use, say
            key, ports = ("view.port", f"port {v.port}") if backend == "foxglove" else \
                ("view.rerun_port", f"rerun_port {v.rerun_port}, web_port {v.web_port}")
            raise ConfigError(cfg.source_file, key, f"cannot start the {backend} live view ({ports}): {exc}") from None
        log.info("live view (%s): %s", backend, sink.address)
        return cls(sink, v, parents, cfg.skeleton.frame_id, rate, rotation, limbs)

    def frame(self, track_id: str, positions: np.ndarray, valid: np.ndarray) -> None:
        """The ingest's newest decoded frame of a track (model frame): kept, drawn with the next scene."""
        with self._lock:
            self._raw[track_id] = (positions, valid)

    def prediction(self, result, newest: np.ndarray | None, now: float) -> None:
        if newest is None or now < self._due.get(result.track_id, 0.0) or not self.sink.wants():
            return
        self._due[result.track_id] = now + 1.0 / self.section.rate_hz
        with self._lock:
            raw, valid = self._raw.get(result.track_id, (None, None))
        to_cell = self.rotation.to_cell
        state = SceneState(result.track_id, result.stamp, to_cell(newest), None if raw is None else to_cell(raw),
                           valid, result.hypotheses[: self.section.hypotheses], result.mean, result.radius90,
                           None if self.limbs is None else self.limbs.limb_radius(result.observed_last))
        self._send(lambda: self.sink.scene(state, self.parents, self.frame_id, self.rate, now))

    def status(self, snap: dict, now: float) -> None:
        self._send(lambda: self.sink.status(status_series(snap), now))

    def _send(self, call) -> None:
        try:
            call()
        except Exception as exc:  # a viewer's trouble never stops a stage
            self.errors += 1
            if self.errors in (1, 10, 100) or self.errors % 1000 == 0:
                log.warning("live view: %s (%d errors)", exc, self.errors)

    def on_track_event(self, event: str, track_id: str) -> None:
        if event == "expired":
            with self._lock:
                self._raw.pop(track_id, None)
            self._due.pop(track_id, None)

    def close(self) -> None:
        self._send(self.sink.close)

