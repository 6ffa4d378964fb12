# The demo cell: `edge-predict --demo` (this file, installed with the package), or from the repository
# `edge-predict --config configs/cell.yaml`. An in-process replay publishes a shipped CMU mocap clip through
# Zenoh on loopback, and the pipeline consumes it as it would a live mocap system: skeleton frames on
# hrc/cell1/skeleton/<track>, predictions (50 hypotheses, 2 s ahead) on hrc/cell1/prediction/<track>; any
# local Zenoh subscriber can connect at tcp/127.0.0.1:7447. Recordings go to recordings/ in the current
# folder with --demo, in the repository's with configs/cell.yaml.
# Every key not set here has its default (docs/reference/configuration.md): this file sets only what the
# demo changes.

source:
  replay:                          # path: shipped:demo-clips (the default)
    subject: S02
    rate_hz: 120                   # the clips are 50 Hz; published at 120 Hz like a mocap system

view:
  backend: auto                    # the live 3D view: rerun when installed (the rerun extra: a web viewer
                                   # at http://127.0.0.1:9090), else foxglove (ws://127.0.0.1:8765)

# Another shipped model (the default is shipped:transfusion-cmu; docs/model-card.md compares them):
# predictor:
#   checkpoint: shipped:transfusion-cmu-4block   # four blocks: slower, more accurate
#   checkpoint: shipped:transfusion-cmu-1block   # one block: faster, less accurate
