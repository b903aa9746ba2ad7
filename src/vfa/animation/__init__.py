"""RGBD animation network (paper Sec. 3.1): encoder, motion dictionaries, generator, dense flow.

Public entry points::

    from vfa.animation import ModelConfig, RGBDAnimator, Animator, save_model, load_model
    model = RGBDAnimator(ModelConfig.preset("tiny-64"))
    out = model(source, driving)               # dict: rgbd, flow, mask, flows, masks, warped, ...
    Animator.from_pretrained("model.safetensors").animate(source, driving, driving_ref)
"""

from .config import PRESETS, ModelConfig
from .inference import Animator
from .model import RGBDAnimator
from .persist import import_lia_checkpoint, load_model, load_pretrained, save_model

__all__ = ["ModelConfig", "PRESETS", "RGBDAnimator", "Animator", "save_model", "load_model",
           "load_pretrained", "import_lia_checkpoint"]
