"""The benchmarks behind ``paramlearn bench ...``: they measure the methods and the ROS
system and write JSON and plots. They build on ``paramlearn_ros.core``,
``paramlearn_ros.nodes`` and ``paramlearn_ros.cli``; nothing at run time imports them."""
