"""Registration of everything this plugin adds to LeRobot."""

import importlib
import logging

# Modules whose import registers a LeRobot config subclass. Missing ones are skipped while the
# project grows, but an import error inside an existing module is raised, not hidden.
_REGISTERING_MODULES = (
    "lerobot_egoavflow.policies.egoavflow.configuration_egoavflow",
    "lerobot_egoavflow.envs.configuration_egoavflow_env",
    "lerobot_egoavflow.hardware",
)


def register() -> None:
    """Import the modules that register the ``egoavflow`` policy and env types."""
    for name in _REGISTERING_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name is None or not name.startswith(err.name):
                raise
            logging.getLogger(__name__).debug("plugin module %s not present yet", name)
