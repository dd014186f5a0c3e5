"""The learner's trial channel: how one trial of a feedforward reaches an arm and comes back.

The learning methods (``paramlearn_ros.core.learning``) see a trial as a function ``theta ->
TrialResult``; a :class:`TrialChannel` is that function for one kind of arm, with the ROS
traffic it needs kept behind it. One implementation per backend:
:class:`~paramlearn_ros.nodes.simulator_channel.SimulatorChannel` (our simulator node's
``feedforward`` protocol) and
:class:`~paramlearn_ros.nodes.joint_trajectory_channel.JointTrajectoryChannel` (any
ros2_control joint_trajectory_controller).
"""

import abc


class TrialFailure(RuntimeError):
    """A trial that did not come back: timeout, or rejected by the arm or its driver."""


class GoalCanceled(TrialFailure):
    """The goal's cancel was accepted: no further trial is sent."""


class TrialChannel(abc.ABC):
    """Runs trials on one arm for the learner's worker thread."""

    @property
    @abc.abstractmethod
    def closed_loop(self):
        """What the learner knows of the arm's controller: the ControllerSettings the
        adaptive method predicts trials with."""

    @abc.abstractmethod
    def run(self, problem, theta):
        """Execute the feedforward of ``theta`` (the structure's parameters) for
        ``problem`` once; a TrialResult of what was measured. Raises TrialFailure with the
        reason when the trial cannot be run or does not come back."""

    @abc.abstractmethod
    def close(self):
        """End every wait at once (the node stops): a trial in flight fails."""

    def stop_motion(self):
        """Stop the arm now if a trial is moving it (a cancel); by default nothing: the
        trial in flight completes."""

    def endpoint_sigma(self, reading_noise):
        """The sigma per axis [m] of a trial's endpoint measured by a sensor whose readings
        have ``reading_noise`` [m, sigma per axis]; by default one reading per trial."""
        return float(reading_noise)

    def executor(self, problem):
        """``theta -> TrialResult`` for ``problem`` (what the methods call)."""
        return lambda theta: self.run(problem, theta)
