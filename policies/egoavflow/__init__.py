"""EgoAVFlow policy (paper section IV): robot policy, future 3D flow model, view policy, SVDD sampling."""

from .configuration_egoavflow import EgoAVFlowConfig
from .modeling_egoavflow import EgoAVFlowPlan, EgoAVFlowPolicy
from .processor_egoavflow import make_egoavflow_pre_post_processors

__all__ = ["EgoAVFlowConfig", "EgoAVFlowPlan", "EgoAVFlowPolicy", "make_egoavflow_pre_post_processors"]
