"""From a decoded frame to a published envelope: tracks, Kalman filter, windows, scheduler, the
prediction stage, the envelope and the live self-score. Plain arrays in, plain arrays out."""
