"""langfold tasks: MuJoCo flex cloth scenes, the five folding families, instructions, oracle and metrics."""
import os as _os

# MuJoCo picks its OpenGL backend when it is first imported, and machines without a display need an
# off-screen one: EGL (Mesa, CPU) by default; a user's own MUJOCO_GL (e.g. osmesa) is respected.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])


def load(family: str, instance: int = 0, split: str = "seen", mode: str = "arm", seed: int = 0,
         stream: str = "eval", **env_kwargs):
    """A FoldingEnv for one task instance (see tasks.env); imports the simulator on first use."""
    from tasks.env import FoldingEnv, TaskSpec
    return FoldingEnv(TaskSpec(family, instance, split, mode, seed, stream), **env_kwargs)
