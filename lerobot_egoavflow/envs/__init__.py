"""LeRobot env integration: ``--env.type=egoavflow`` (:mod:`.configuration_egoavflow_env`).

The plugin's discovery module imports the configuration module, which registers the env type with
LeRobot and the gym ids ``EgoAVFlow/<task>-v0`` with gymnasium.
"""
