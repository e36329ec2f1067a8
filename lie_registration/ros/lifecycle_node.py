"""
The registration node as a managed (lifecycle) node, for Nav2-style bring-up.

``ros2 run lie_registration registration_lifecycle_node`` starts the same
node as ``registration_node`` (ros/registration_core.py: parameters,
topics, QoS, diagnostics, worker) under the name ``registration_node``,
unconfigured; a lifecycle manager (nav2_lifecycle_manager,
``ros2 lifecycle set /registration_node configure``, launch_ros's
LifecycleNode events) then drives it:

* configure: validates the parameters (a refusal is FAILURE with its
  reason logged; the node stays unconfigured), creates the publishers
  (lifecycle publishers: silent until activated), the /tf broadcasters,
  the status timer and the worker, which warms up;
* activate: subscribes to the inputs and enables the publishers;
* deactivate: unsubscribes and forgets waiting jobs; the publishers go
  silent (a pair in hand is finished but not published);
* cleanup: stops the worker and destroys the publishers and timer;
  shutdown does the same from any state.

The ``node.*`` parameters that shape the wiring may change while the node
is unconfigured (``ros2 param set``, then configure), not otherwise;
the others apply to the next pair in any state, as in the plain node.
"""

import sys
from typing import Callable, List, Optional

from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

from lie_registration.ros.parameters import StartupError
from lie_registration.ros.registration_core import RegistrationCore
from lie_registration.ros.registration_node import NAME, usage
from lie_registration.ros.spin import spin_node
from lie_registration.rosmsg.usage import wants_help

EXECUTABLE = "registration_lifecycle_node"
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE


class RegistrationLifecycleNode(RegistrationCore, LifecycleNode):
    """registration_node with configure/activate/deactivate/cleanup."""

    def __init__(self, *, tf_broadcaster_factory: Optional[Callable] = None,
                 **kwargs):
        """Declare the parameters; the node starts unconfigured."""
        LifecycleNode.__init__(self, NAME, **kwargs)
        self._configured = False
        try:
            self._core_init(tf_broadcaster_factory, read_only_wiring=False)
        except StartupError:
            self.destroy_node()         # no half-made node left in the graph
            raise

    def _publisher_factory(self) -> Callable:
        return self.create_lifecycle_publisher

    def _destroy_publisher(self, publisher) -> None:
        self.destroy_lifecycle_publisher(publisher)

    def _wiring_changeable(self) -> bool:
        return not self._configured

    def on_configure(self, state) -> TransitionCallbackReturn:
        """Validate, create the outputs and start the worker."""
        try:
            self.configure()
        except StartupError as err:
            self.get_logger().error(f"configure refused: {err}")
            self.cleanup()
            return FAILURE
        self._configured = True
        return LifecycleNode.on_configure(self, state)

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Subscribe; enable the lifecycle publishers."""
        try:
            self.activate()
        except StartupError as err:
            self.get_logger().error(f"activate refused: {err}")
            self.deactivate()
            return FAILURE
        return LifecycleNode.on_activate(self, state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Unsubscribe; silence the publishers."""
        self.deactivate()
        return LifecycleNode.on_deactivate(self, state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Stop the worker and destroy the outputs."""
        self.cleanup()
        self._configured = False
        return LifecycleNode.on_cleanup(self, state)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """Clean up from whatever state the node is in."""
        self.cleanup()
        self._configured = False
        return LifecycleNode.on_shutdown(self, state)

    def destroy_node(self) -> None:
        """
        Stop the worker if configured, then the node.

        rclpy's lifecycle state machine holds the node's handle until it is
        garbage collected, which keeps the node in the ROS graph: it is
        released here first.
        """
        if hasattr(self, "_cond"):      # set up by _core_init
            self.cleanup()
        self._state_machine.destroy_when_not_in_use()
        LifecycleNode.destroy_node(self)


DESCRIPTION = ("registration_node as a managed node: configure, activate, "
               "deactivate and cleanup by lifecycle transitions (it starts "
               "unconfigured); the node.* parameters change only while it "
               "is unconfigured.")


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run ... registration_lifecycle_node``."""
    argv = sys.argv if args is None else args
    if wants_help(argv[1:]):
        print(usage(EXECUTABLE, DESCRIPTION, read_only=()))
        return 0
    return spin_node(RegistrationLifecycleNode, args, NAME)


if __name__ == "__main__":
    sys.exit(main())
