"""Image-based optical flow for irradiance and residual (seed-notes §3)."""
from services.flow.estimate import FlowParams, FlowResult, flow_between
from services.flow.stage import flow_frames, flow_pair

__all__ = ["FlowParams", "FlowResult", "flow_between", "flow_frames", "flow_pair"]
