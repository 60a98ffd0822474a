"""Running a trained EgoAVFlow policy on the egoavflow_rig (docs/deploy.md).

``lerobot-rollout --robot.type=egoavflow_rig --policy.path=CHECKPOINT`` runs it: the checkpoint's
processors carry the rig steps (``processor_egoavflow``). :mod:`.configure` sets those steps' rig
settings in a checkpoint (``egoavflow-deploy-config``); :mod:`.rollout` is ``lerobot-rollout`` with
the policy handed to the steps, so each replan's planned visibility reward is logged too
(``egoavflow-deploy``).
"""
