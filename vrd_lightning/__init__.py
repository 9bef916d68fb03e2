"""VRD-Lightning: Vectorized Representation Dreamer for multi-agent motion forecasting."""

__version__ = "0.1.0"
