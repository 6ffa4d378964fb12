# A cell whose people come from the Azure Kinect ROS driver (microsoft/Azure_Kinect_ROS_Driver with body tracking
# on), through edge-ros2 beside edge-predict: the driver's body_tracking_data in; predictions, status and RViz
# markers out on the ROS 2 system's RMW. Run the two from the repository root (the driver publishes on its own):
#   .venv/bin/edge-predict --config examples/ros2_azure_kinect_cell.yaml
#   .venv-ros2/bin/edge-ros2 --config examples/ros2_azure_kinect_cell.yaml
# In RViz: Fixed Frame "cell" (or a frame a static transform joins to it), and a MarkerArray display on
# /hrc/cell1/markers. Every key not set here has its default (docs/reference/configuration.md).

source:
  kind: zenoh                      # frames come on Zenoh (from edge-ros2), not from the embedded replay

skeleton:
  preset: azure_kinect32           # the Body Tracking SDK's 32 joints in its order, millimetres, its depth camera
                                   # frame (x right, y down, z forward): what edge-ros2 makes of the driver's markers
  up_axis: z                       # the cell frame as ROS has it (REP 103): z up, so RViz shows people upright
  sensor_to_cell:                  # the camera after the turn of its y down onto the cell's z up looks along the
    translation: [0.0, -3.0, 1.2]  # cell's +y, its x along the cell's x: here 1.2 m high, 3 m from the origin,
    rotation: [0.0, 0.0, 0.0, 1.0] # level, facing the origin
  clock: arrival                   # the driver stamps frames by the camera's clock: with the driver on another
                                   # host, stamp them by their arrival, keeping the camera's spacing

ros2:
  bridge:
    azure_kinect_topic: /body_tracking_data  # the driver's topic (in its namespace: here the root)
    azure_kinect_track_prefix: kinect        # the driver's body 1 is track kinect1
