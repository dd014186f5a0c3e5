"""The ROS 2 layer: the three nodes and their message conversions.

``knowledge_store_node``, ``simulator_node`` and ``learner_node`` are thin adapters around
``paramlearn_ros.core``; ``ros_common`` and ``ros_messages`` convert between messages and
the core's types; ``supervision`` and ``trial_auth`` are what the nodes share. This layer
imports ``core``, never ``cli``; ``core`` never imports this layer, nor rclpy.
"""
