"""ROS 2 without a ROS install: an environment of the ROS 2 Jazzy wheels, the ``transfusion_msgs`` package
built there by colcon (:mod:`edge.ros2.setup`), and an ``rclpy`` node that carries the predictor's topics to
whatever RMW the cell runs (``edge-ros2``)."""
