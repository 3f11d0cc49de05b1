"""Networks of the SurroundDepth recipe: ResNet encoder, cross-view transformer, depth decoder,
joint pose network; `SurroundDepthModel` puts them together from one `ModelConfig`."""

from ..config import ModelConfig
from .cvt import CrossViewTransformer
from .decoder import DepthDecoder, disp_to_depth
from .model import SurroundDepthModel
from .pose import PoseNetwork
from .resnet import ResNetEncoder, load_encoder_weights

__all__ = [
    "CrossViewTransformer",
    "DepthDecoder",
    "ModelConfig",
    "PoseNetwork",
    "ResNetEncoder",
    "SurroundDepthModel",
    "disp_to_depth",
    "load_encoder_weights",
]
