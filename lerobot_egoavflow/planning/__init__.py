"""Test-time view planning (paper section IV-B and Algorithm 1): the visibility reward scored by mesh
raycasting, the SVDD sampler that maximises it, and the environment mesh M^e it is scored against.

Planning knows nothing of the networks: the sampler takes a denoiser callable, the reward takes
poses, points and meshes. The policy (``lerobot_egoavflow.policies.egoavflow``) calls it.
"""
