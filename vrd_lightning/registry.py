"""Imports every model class, so that the CLI selects them by name (``--model=ConstantVelocity``)."""

from vrd_lightning.forecasting import ConstantVelocity  # noqa: F401
from vrd_lightning.module import VRD  # noqa: F401
