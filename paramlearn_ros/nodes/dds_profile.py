"""The Fast DDS profile of our processes (``fastdds_profile.xml``, which explains each
setting): a command-line client discovers the nodes in well under a second, and a service
waits for a new client's reader instead of dropping its answer. No ROS imports: the command
line sets it before anything starts rclpy."""

import os
from pathlib import Path

PROFILE = Path(__file__).with_name('fastdds_profile.xml')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def use_discovery_profile(environment=os.environ):
    """Point ``environment`` at :data:`PROFILE` unless it names a Fast DDS profiles file
    already (the user's choice wins); returns it. Call it before the process's first rclpy
    context: Fast DDS loads its default profiles once, with its first participant."""
    if not any(environment.get(name) for name in PROFILE_VARIABLES):
        environment[PROFILE_VARIABLES[0]] = str(PROFILE)
    return environment
