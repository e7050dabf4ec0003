"""VolumeDP and its baselines as methods of one policy core (VolumeDP paper, Sec. III).

    from vdp_jax.presets import model_config
    from vdp_jax.models import make_policy

    policy = make_policy(model_config("tiny"))   # config.method picks the method (METHODS)
"""

from vdp_jax.models.methods import METHODS, Aux, Method, register_method
from vdp_jax.models.policy import Policy, make_policy

__all__ = ["METHODS", "Aux", "Method", "Policy", "make_policy", "register_method"]
