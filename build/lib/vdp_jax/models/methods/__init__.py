"""Methods by name (`METHODS`), each an encoder and an action head under the policy core.

Importing this package registers the built-in methods: "volumedp" and "bc" (volumedp.py),
"diffusion_policy" and "dit_block_policy" (baselines.py). A new method is one module with a
`Method` subclass decorated by `register_method`, plus its config fields and tests.
"""

from vdp_jax.models.methods import baselines, volumedp
from vdp_jax.models.methods.base import METHODS, Aux, Method, register_method

__all__ = ["METHODS", "Aux", "Method", "register_method", "baselines", "volumedp"]
