"""Task definitions: context samplers and pure-JAX success / collision checks."""

from diffdef_jax.sim.tasks import packaging, retraction

TASK_MODULES = {"retraction": retraction, "packaging": packaging}


def task_module(task: str):
    """The task module ("retraction" or "packaging"); unknown task -> ValueError."""
    try:
        return TASK_MODULES[task]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; expected one of {tuple(TASK_MODULES)}") from None
