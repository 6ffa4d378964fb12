"""transfusion-edge: streaming TransFusion human-motion prediction for HRC cells."""

__version__ = "0.1.0"
