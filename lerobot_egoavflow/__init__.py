"""lerobot-egoavflow: EgoAVFlow (manipulation and active vision from egocentric human videos via 3D flow).

Data flows one way: raw recordings -> ``lerobot_egoavflow.conversion`` -> LeRobotDataset ->
``lerobot_egoavflow.policies.egoavflow`` (sub-models -> SVDD sampler -> visibility reward) -> environment.
"""

__version__ = "0.1.0"
