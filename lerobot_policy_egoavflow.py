"""LeRobot's discovery entry point.

``lerobot.utils.import_utils.register_third_party_plugins`` imports every installed distribution whose
name starts with ``lerobot_policy_`` by that name; importing this module registers the ``egoavflow``
policy config (and, once present, the ``egoavflow`` env config) with LeRobot's draccus registries.
"""

from lerobot_egoavflow.plugin import register

register()
