"""What runs where: the app that wires the stages, its threads and loops, the model processes,
hot swap, status and the command line."""
