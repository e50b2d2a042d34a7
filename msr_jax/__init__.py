"""msr-jax: goal-conditioned RL with Margin-Based Policy Self-Regularization.

The library face is `msr_loss` (add it to any JAX agent's policy loss);
`gaussian_kl` and `sample_goal_perturbations` are its pieces, and `worst_case_goals` finds
the adjacent goal the policy is least continuous at.
"""


def _version() -> str:
    """The installed distribution's version; pyproject.toml's where the package runs from a
    source tree that was never installed (no metadata)."""
    from importlib import metadata

    try:
        return metadata.version("msr-jax")
    except metadata.PackageNotFoundError:
        import tomllib
        from pathlib import Path

        try:
            with open(Path(__file__).resolve().parents[1] / "pyproject.toml", "rb") as fh:
                project = tomllib.load(fh).get("project", {})
        except (OSError, tomllib.TOMLDecodeError):
            project = {}
        return project.get("version", "0+unknown") if project.get("name") == "msr-jax" else "0+unknown"


__version__ = _version()  # before the imports below: modules they load may read it
del _version

from msr_jax.msr import MSRConfig, gaussian_kl, msr_loss, sample_goal_perturbations  # noqa: E402
from msr_jax.worst_case import WorstCase, worst_case_goals  # noqa: E402

__all__ = ["MSRConfig", "WorstCase", "gaussian_kl", "msr_loss", "sample_goal_perturbations", "worst_case_goals"]
