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


__version__ = _version()
del _version

__all__ = ["MSRConfig", "WorstCase", "adversarial_perturbations", "gaussian_kl", "msr_loss",
           "sample_goal_perturbations", "worst_case_goals"]
_WORST_CASE = ("WorstCase", "adversarial_perturbations", "worst_case_goals")


def __getattr__(name: str):
    """The library face, imported on first use: `import msr_jax.runner.signals` (what a
    command puts in place first, so a Ctrl-C while JAX loads is one line) loads no JAX."""
    if name in _WORST_CASE:
        from msr_jax import worst_case

        return getattr(worst_case, name)
    if name in __all__:
        from msr_jax import msr

        return getattr(msr, name)
    raise AttributeError(f"module 'msr_jax' has no attribute {name!r}")
