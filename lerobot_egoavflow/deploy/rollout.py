"""``egoavflow-deploy``: ``lerobot-rollout`` (same arguments, same strategies) with the policy handed to
the rig steps, so that every replan logs the plan's visibility reward next to the realised visibility.

LeRobot's rollout keeps the policy to itself and a processor step sees only observations or actions,
so under plain ``lerobot-rollout`` the per-replan log has the realised visibility only.
"""

# No `from __future__ import annotations`: LeRobot's parser.wrap reads the config class from the
# annotation object.
import logging

from lerobot.configs import parser
from lerobot.rollout import RolloutConfig, build_rollout_context, create_strategy
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.process import ProcessSignalHandler
from lerobot.utils.utils import init_logging
from lerobot.utils.visualization_utils import init_visualization, shutdown_visualization

from lerobot_egoavflow.policies.egoavflow.processor_egoavflow import EgoAVFlowLivePerceptionStep

logger = logging.getLogger(__name__)


@parser.wrap()
def deploy(cfg: RolloutConfig) -> None:
    init_logging()
    if cfg.display_data:
        init_visualization(cfg.display_mode, session_name="rollout", ip=cfg.display_ip, port=cfg.display_port)
    shutdown_event = ProcessSignalHandler(use_threads=True, display_pid=False).shutdown_event
    ctx = build_rollout_context(cfg, shutdown_event)
    steps = [s for s in ctx.policy.preprocessor.steps if isinstance(s, EgoAVFlowLivePerceptionStep)]
    if not steps:
        logger.warning("the policy's preprocessor has no rig steps (egoavflow-deploy-config adds them)")
    for step in steps:
        step.attach_policy(ctx.policy.policy)
    strategy = create_strategy(cfg.strategy)
    try:
        strategy.setup(ctx)
        strategy.run(ctx)
    except KeyboardInterrupt:
        logger.info("interrupted")
    finally:
        strategy.teardown(ctx)
        if cfg.display_data:
            shutdown_visualization(cfg.display_mode)


def main() -> None:
    register_third_party_plugins()
    deploy()


if __name__ == "__main__":
    main()
