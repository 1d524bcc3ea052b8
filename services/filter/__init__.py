"""Spatio-temporal joint NL-means per component, and recombination (seed-notes §4)."""
from services.filter.nlmeans import NLMeansParams, WindowFrame, joint_nlmeans
from services.filter.stage import filter_frame

__all__ = ["NLMeansParams", "WindowFrame", "filter_frame", "joint_nlmeans"]
