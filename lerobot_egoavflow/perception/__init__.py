"""Live perception (paper Algorithm 1's observations on a real rig): the query points tracked in the
colour stream, unprojected with live depth and the camera's pose into the dataset's 3D flow, and the
scene mesh fused from live depth with the robots masked out.

It produces exactly the features the converter writes (:mod:`lerobot_egoavflow.features`), through the
same depth reading and last-valid rule (:mod:`lerobot_egoavflow.flow3d`), so a policy trained on
converted recordings sees the same kind of input on the rig and in ``--env.perception=live``.
"""
