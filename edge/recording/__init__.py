"""Sessions on disk: the MCAP recorder and its tap, recovery of a truncated file, and replay."""
