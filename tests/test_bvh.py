"""BVH import (trainer/data/bvh/) against real CMU files and the shared dataset's conversion.

Test data (tests/data/, CMU Graphics Lab Motion Capture Database, mocap.cs.cmu.edu; redistribution in
products allowed, see shared/data/README.md):

- ``02_03.bvh``: take 02_03 (run/jog), cgspeed MotionBuilder-style skeleton, unmodified.
- ``131_01_first140.bvh``: take 131_01, cgspeed 3ds-Max-style skeleton, MOTION cut to its first 140 frames.
- ``S02_02_03_ref50.npy`` / ``S131_131_01_ref50.npy``: the first 50 frames (float32 [50, 17, 3], metres)
  of ``S02/02_03`` and ``S131/131_01`` in shared/data/cmu/clips.npz, as converted by the dataset's authors
  (02_03 from this very file; 131_01 from bvh11's copy of the same take, rescaled to metres).

Tolerance for the reference comparisons: 0.1 mm. The reference was produced by the same procedure
(repairs, slerp resampling, FK, placement) from the same motion, and the measured deviation is float32
rounding (02_03: 0.25 um; 131_01: 7 um from the rounding of bvh11's metre file). 0.1 mm leaves >10x
headroom for platform float differences, yet fails on every real mistake: a wrong joint mapping or a
missing thorax / wrist repair moves joints by centimetres, and even the rounded unit 0.05644 m instead of
0.0254/0.45 m moves 02_03's root by 0.29 mm.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from trainer.data.bvh.convert import convert_bvh, fast_frames, good_runs
from trainer.data.bvh.folder import import_bvh_folder
from trainer.data.bvh.kinematics import forward_kinematics, local_motion, quat_to_matrix, rest_positions, slerp
from trainer.data.bvh.parse import BvhError, parse_bvh
from trainer.data.bvh.scale import CMU_UNIT_M, detect_scale
from trainer.data.bvh.styles import JOINT_NAMES, PARENTS, detect_style, repair_offsets

DATA = Path(__file__).parent / "data"
MB = DATA / "02_03.bvh"
MAX = DATA / "131_01_first140.bvh"
TOL_M = 1e-4
# bones whose length must not change: all but Hip->Spine and Thorax->Neck, which span several BVH joints
RIGID = [j for j in range(1, 17) if JOINT_NAMES[j] not in ("Spine", "Neck")]


def bone_lengths(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x[:, 1:] - x[:, list(PARENTS[1:])], axis=-1)


@pytest.fixture(scope="module")
def mb():
    return convert_bvh(MB)


@pytest.fixture(scope="module")
def mx():
    return convert_bvh(MAX)


# ---------------------------------------------------------------------------------------------- parsing

def test_parse_real_file():
    bvh = parse_bvh(MB)
    assert bvh.frames == 174 and bvh.fps == 120.0
    assert bvh.names[0] == "Hips" and bvh.channels[0][:3] == ("xposition", "yposition", "zposition")
    assert "Head_End" in bvh.names and bvh.end_site[bvh.index("Head_End")]
    assert bvh.parents[bvh.index("Head_End")] == bvh.index("Head")
    assert bvh.motion.shape == (174, sum(len(c) for c in bvh.channels)) == (174, 96)
    assert bvh.motion[1, 0] == pytest.approx(9.2872)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    m = np.eye(3)
    m[j, j], m[j, k], m[k, j], m[k, k] = c, -s, s, c
    return m


def test_channel_orders_and_fk(tmp_path):
    """Any permutation of rotation channels composes in the listed order (R = R1 R2 R3), End Sites included."""
    text = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Zposition Xposition Yposition Xrotation Zrotation Yrotation
  JOINT a
  {
    OFFSET 1 2 3
    CHANNELS 3 Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0.5 -1 2
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.02
3 1 2 10 20 30 40 50 60
0 0 0 0 0 0 0 0 0
"""
    path = tmp_path / "t.bvh"
    path.write_text(text)
    bvh = parse_bvh(path)
    assert bvh.names == ["root", "a", "a_End"] and bvh.parents == [-1, 0, 1] and bvh.fps == 50.0
    q, t = local_motion(bvh)
    pos = forward_kinematics(quat_to_matrix(q), bvh.offsets[None] + t, bvh.parents)
    r0 = _rot("X", 10) @ _rot("Z", 20) @ _rot("Y", 30)
    r1 = _rot("Y", 40) @ _rot("X", 50) @ _rot("Z", 60)
    root = np.array([1.0, 2.0, 3.0])  # Xposition 1, Yposition 2, Zposition 3
    a = root + r0 @ np.array([1.0, 2, 3])
    end = a + r0 @ r1 @ np.array([0.5, -1, 2])
    np.testing.assert_allclose(pos[0], [root, a, end], atol=1e-12)
    np.testing.assert_allclose(pos[1], [[0, 0, 0], [1, 2, 3], [1.5, 1, 5]], atol=1e-12)


def test_slerp_endpoints_and_midpoint():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = -np.array([np.cos(0.5), np.sin(0.5), 0, 0])  # 1 rad about x, in the far hemisphere
    mid = slerp(q0, q1, np.array(0.5))
    np.testing.assert_allclose(np.abs(mid), [np.cos(0.25), np.sin(0.25), 0, 0], atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, np.array(0.0)), q0, atol=1e-12)


# ---------------------------------------------------------------------------------------------- mapping

def test_styles_detected_from_names():
    assert detect_style(parse_bvh(MB).names).name == "mb"
    assert detect_style(parse_bvh(MAX).names).name == "max"
    with pytest.raises(BvhError, match="unknown BVH skeleton"):
        detect_style(["Hips", "Spine"], "x.bvh")


def test_repairs_and_scale(mb, mx):
    assert mb.repaired_offsets == ["Neck", "LeftShoulder", "RightShoulder", "LeftFingerBase", "LThumb",
                                   "RightFingerBase", "RThumb"]
    assert mx.repaired_offsets == ["LeftWrist*1.50", "RightWrist*1.50", "lowerneck", "LeftCollar", "RightCollar"]
    assert mb.scale_to_m == mx.scale_to_m == pytest.approx(0.0254 / 0.45) and mb.unit == "cmu"
    bvh = parse_bvh(MB)
    off, _ = repair_offsets(bvh, detect_style(bvh.names))
    np.testing.assert_array_equal(off[bvh.index("Neck")], bvh.offsets[bvh.index("Spine1")])
    np.testing.assert_array_equal(off[bvh.index("LeftFingerBase")], 0.5 * bvh.offsets[bvh.index("LeftHand")])
    # the same skeleton written in metres or centimetres is detected as such
    style = detect_style(bvh.names)
    assert detect_scale(off * CMU_UNIT_M, bvh, style) == (1.0, "m")
    assert detect_scale(off * CMU_UNIT_M * 100, bvh, style) == (0.01, "cm")
    with pytest.raises(BvhError, match="cannot detect the length unit"):
        detect_scale(off * 0.3, bvh, style)  # a 4.5 unit leg: 25 cm or 4.5 m, no human


# ---------------------------------------------------------------------------------------------- conversion

def test_mb_shapes_rate_cleaning(mb):
    assert mb.style == "mb" and mb.source_fps == 120.0 and mb.source_frames == 174
    assert [p.kept for p in mb.pieces] == [(2, 174)] and mb.dropped_fast_frames == 2  # T-pose frame 0 cut
    (piece,) = mb.pieces
    assert piece.name == "02_03"
    assert piece.positions.shape == (72, 17, 3) and piece.positions.dtype == np.float32  # 171/120 s at 50 Hz
    assert piece.positions[0, 0, 0] == 0 and piece.positions[0, 0, 2] == 0
    assert piece.floor_shift_m == pytest.approx(-0.0003, abs=5e-5)  # clips.npz meta: -0.0003
    assert len(convert_bvh(MB, rate=30).pieces[0].positions) == 43


def test_mb_matches_reference(mb):
    ref = np.load(DATA / "S02_02_03_ref50.npy")
    ours = mb.pieces[0].positions[:50]
    err = np.linalg.norm(ours - ref, axis=-1)
    assert err.max() < TOL_M, f"max deviation {err.max() * 1e3:.3f} mm"


def test_max_matches_reference(mx):
    """The trimmed file has its own floor (estimated over 140 frames only): y may differ by a constant."""
    ref = np.load(DATA / "S131_131_01_ref50.npy")
    ours = mx.pieces[0].positions[:50]
    diff = (ours - ref).astype(np.float64)
    dy = diff[..., 1].mean()
    assert dy == pytest.approx(mx.pieces[0].floor_shift_m - 0.0186, abs=1e-4)  # full take's floor_shift_m: 0.0186
    diff[..., 1] -= dy
    err = np.linalg.norm(diff, axis=-1)
    assert err.max() < TOL_M, f"max deviation {err.max() * 1e3:.3f} mm"


def test_bones_rigid_after_resampling():
    """At a rate that is no divisor of 120 Hz, limb and head bones keep their rest-pose length exactly."""
    bvh = parse_bvh(MB)
    style = detect_style(bvh.names)
    off, _ = repair_offsets(bvh, style)
    rest = rest_positions(off * CMU_UNIT_M, bvh.parents)[[bvh.index(style.joints[n]) for n in JOINT_NAMES]]
    rest_len = bone_lengths(rest[None])[0]
    x = convert_bvh(MB, rate=37).pieces[0].positions
    assert len(x) == 53
    dev = np.abs(bone_lengths(x) - rest_len)[:, [j - 1 for j in RIGID]]
    assert dev.max() < 1e-5, f"bone length changes by {dev.max() * 1e3:.4f} mm"
    # the check has teeth: linear interpolation of positions (not rotations) shortens bones measurably
    from trainer.data.dataset import resample
    lin = resample(convert_bvh(MB, rate=120).pieces[0].positions, 120, 37)
    assert (np.abs(bone_lengths(lin) - rest_len)[:, [j - 1 for j in RIGID]]).max() > 1e-4


def test_glitch_splits_take(tmp_path):
    lines = MB.read_text().splitlines()
    first = lines.index("Frame Time: .0083333") + 1
    row = lines[first + 90].split()
    row[0] = str(float(row[0]) + 5.0)  # root jumps 28 cm for one frame: > 12 m/s
    lines[first + 90] = " ".join(row)
    path = tmp_path / "02_03.bvh"
    path.write_text("\n".join(lines) + "\n")
    conv = convert_bvh(path, min_seconds=0.5)
    assert [p.kept for p in conv.pieces] == [(2, 89), (92, 174)] and conv.dropped_fast_frames == 5
    assert [p.name for p in conv.pieces] == ["02_03_p1", "02_03_p2"]
    assert all(p.positions[0, 0, 0] == 0 and p.positions[0, 0, 2] == 0 for p in conv.pieces)
    assert convert_bvh(path).pieces == []  # with 1 s minimum both pieces (0.72 s, 0.68 s) are dropped


def test_cleaning_rules():
    pos = np.zeros((10, 17, 3))
    pos[5:, 3, 0] = 1.0  # one 1 m step between frames 4 and 5 at 10 Hz: 10 m/s
    assert not fast_frames(pos, 10.0, 12.0).any()
    bad = fast_frames(pos, 20.0, 12.0)
    assert bad.tolist() == [False] * 4 + [True, True] + [False] * 4
    assert good_runs(bad, 20.0, 0.15) == [(0, 4), (6, 10)]
    assert good_runs(bad, 20.0, 0.16) == []


# ---------------------------------------------------------------------------------------------- errors

@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("MOTION", "MOTON"), "no MOTION section"),
    (lambda t: t.replace("OFFSET 2.59720 -7.13576 0.00000", "OFFSET 2.59720 -7.13576"), "expected a number"),
    (lambda t: t.replace("CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 3 Zrotation Yrotation Wrotation", 1),
     "unknown channel"),
    (lambda t: t.replace("Frames: 174", "Frames: 175"), "expected 175 frames x 96 channels"),
    (lambda t: t.replace("-34.2762", "-34.27x2", 1), "is not a number"),
    (lambda t: t.split("MOTION")[0].rsplit("}", 3)[0] + "\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n", "line"),
    (lambda t: t.replace("Frame Time: .0083333", "Frame Time: 0"), "bad frame time"),
])
def test_malformed_file_names_the_file(tmp_path, edit, message):
    path = tmp_path / "broken_01.bvh"
    path.write_text(edit(MB.read_text()))
    with pytest.raises(BvhError, match=message) as info:
        convert_bvh(path)
    assert str(path) in str(info.value)


# ---------------------------------------------------------------------------------------------- folder / CLI

def test_cli_end_to_end(tmp_path, caplog):
    from trainer.cli import main
    from trainer.data.dataset import load_dataset

    src = tmp_path / "bvh"
    (src / "131").mkdir(parents=True)
    shutil.copy(MB, src / "02_03.bvh")
    shutil.copy(MAX, src / "131" / "131_01.bvh")  # subfolders are searched too
    (src / "notes.txt").write_text("not a bvh")
    out = tmp_path / "out" / "x.npz"
    assert main(["import-bvh", str(src), "--out", str(out)]) == 0

    meta = json.loads((out.parent / "meta.json").read_text())
    assert meta["joint_names"] == list(JOINT_NAMES) and meta["parents"] == list(PARENTS)
    assert meta["fps"] == 50.0 and meta["up_axis"] == "y" and meta["units"] == "meters"
    assert meta["split"]["train"] == ["S02", "S131"] and meta["split"]["test"] == []
    clip = meta["clips"]["S02"]["02_03"]
    assert clip["source_path"] == "02_03.bvh" and clip["source_fps"] == 120.0 and clip["frames"] == 72
    assert clip["kept_source_frames"] == [[2, 174]] and clip["skeleton"] == "mb"
    assert meta["clips"]["S131"]["131_01"]["skeleton"] == "max"
    assert sorted(p.name for p in out.parent.iterdir()) == ["meta.json", "x.npz"]  # no temp files left

    ds = load_dataset(out)
    assert ds.rate == 50.0 and ds.skeleton.joint_names == JOINT_NAMES
    assert sorted(ds.clips) == ["S02", "S131"] and ds.clips["S02"]["02_03"].shape == (72, 17, 3)
    assert ds.clips["S131"]["131_01"].shape == (58, 17, 3)
    np.testing.assert_allclose(ds.clips["S02"]["02_03"][:50], np.load(DATA / "S02_02_03_ref50.npy"), atol=TOL_M)
    assert ds.subjects("train") == ["S02", "S131"]

    # --subject and --rate; a second import replaces the files
    assert main(["import-bvh", str(src / "02_03.bvh"), "--out", str(out), "--rate", "25", "--subject", "cell"]) == 0
    ds = load_dataset(out)
    assert list(ds.clips) == ["cell"] and ds.rate == 25.0 and ds.clips["cell"]["02_03"].shape == (36, 17, 3)

    # a malformed file: the CLI reports it (exit 2) and leaves the previous output alone
    (src / "02_03.bvh").write_text(MB.read_text().replace("Frames: 174", "Frames: 17"))
    before = out.read_bytes()
    assert main(["import-bvh", str(src), "--out", str(out)]) == 2
    assert str(src / "02_03.bvh") in caplog.text
    assert out.read_bytes() == before


def test_folder_errors(tmp_path):
    with pytest.raises(BvhError, match="no .bvh files"):
        import_bvh_folder(tmp_path, tmp_path / "x.npz")
    shutil.copy(MB, tmp_path / "walk.bvh")
    with pytest.raises(BvhError, match="pass --subject"):
        import_bvh_folder(tmp_path, tmp_path / "x.npz")
    (tmp_path / "x.meta.json").write_text("{}")  # stale metadata that load_dataset would prefer
    meta = import_bvh_folder(tmp_path, tmp_path / "x.npz", subject="S99")
    assert list(meta["clips"]["S99"]) == ["walk"]
    assert json.loads((tmp_path / "x.meta.json").read_text()) == json.loads((tmp_path / "meta.json").read_text())
