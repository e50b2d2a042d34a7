"""msr-jax: goal-conditioned RL with Margin-Based Policy Self-Regularization.

The library face is `msr_loss` (add it to any JAX agent's policy loss);
`gaussian_kl` and `sample_goal_perturbations` are its pieces.
"""

from msr_jax.msr import MSRConfig, gaussian_kl, msr_loss, sample_goal_perturbations

__all__ = ["MSRConfig", "gaussian_kl", "msr_loss", "sample_goal_perturbations"]
__version__ = "0.1.0"
