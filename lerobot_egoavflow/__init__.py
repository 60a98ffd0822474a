"""lerobot-egoavflow: EgoAVFlow (manipulation and active vision from egocentric human videos via 3D flow).

Data flows one way: raw recordings -> ``lerobot_egoavflow.conversion`` -> LeRobotDataset ->
``lerobot_egoavflow.policies.egoavflow`` (sub-models) -> ``lerobot_egoavflow.planning`` (SVDD sampler,
visibility reward, scene mesh) -> ``lerobot_egoavflow.sim`` / robots -> ``lerobot_egoavflow.experiments``.
"""

__version__ = "0.1.0"
