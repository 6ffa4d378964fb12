"""Import of CMU BVH files into the benchmark layout (``positions_3d`` npz + ``meta.json``).

The conversion reproduces what ``shared/data/cmu/meta.json`` describes for its BVH sources:

1. **Parse** the BVH (any channel order, position channels on any joint, End Sites, free-form
   whitespace) into a joint table; End Sites become channel-less joints named ``<parent>_End``.
2. **Map** the BVH joints to the 17 Human3.6M-order joints with a name table per skeleton style
   (:data:`STYLES`), chosen from the joint names present in the file.
3. **Repair** the zero-length bones of the ASF->BVH conversions (``skeleton_repairs``): the thorax
   (children of the upper-back joint with a zero OFFSET get 1.0 x the upper-back OFFSET) and the
   wrist (zero OFFSETs below the lower-forearm joint get 0.5 x the forearm OFFSET; in 3ds-Max style
   files, where the wrist rotation sits at the end of the forearm, the forearm OFFSET is scaled by 1.5).
4. **Scale** to metres: the unit is detected from the rest-pose leg length (see :func:`detect_scale`).
5. **Clean** at the source rate: a frame step where any of the 17 joints moves faster than
   ``max_speed`` (12 m/s) removes both frames of the step; the take is split there and pieces shorter
   than ``min_seconds`` (1.0 s, measured as the time span ``(frames - 1) / fps``) are dropped.
6. **Resample** each piece from the source rate to ``rate`` by slerping every joint's local rotation
   (quaternions) and linearly interpolating translations, then forward kinematics: bones stay rigid.
7. **Place** each piece: y-up (the BVH's own frame), its first-frame root at x = z = 0, and y = 0 the
   floor, estimated per take as the 2nd percentile (linear) over all its source frames of the lowest
   foot point (toe joints and their End Sites). This reproduces ``floor_shift_m`` of ``clips.npz``
   exactly (02_03: -0.0003, 131_01: 0.0186); the pieces of a split take share one floor.

The modules, in that order: :mod:`.parse` (the file -> :class:`~.parse.Bvh`), :mod:`.styles` (the name
tables and the repairs), :mod:`.scale` (the unit), :mod:`.kinematics` (rotations, resampling, forward
kinematics), :mod:`.convert` (one file -> cleaned, placed pieces) and :mod:`.folder`, whose
``import_bvh_folder`` writes the npz (atomically) and a ``meta.json`` beside it.
"""
