"""langfold tasks: MuJoCo flex cloth scenes, the five folding families, instructions, oracle and metrics."""
import os as _os

# MuJoCo picks its OpenGL backend when it is first imported, and machines without a display need an
# off-screen one: EGL (Mesa, CPU) by default; a user's own MUJOCO_GL (e.g. osmesa) is respected.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])


def _load_triton_before_mesa() -> None:
    """Where triton is installed (torch's CUDA build brings it), import it before anything loads Mesa.

    Mesa's software renderer and triton each link their own LLVM, and in one process the first copy
    loaded wins the shared symbols: once `dm_control.mjcf` had initialised EGL (which loads Mesa's
    libLLVM), importing triton (which `torch.utils.flop_counter` does, so `bench capacity` and the capacity
    step of `bench run`) died with a segmentation fault, under EGL and OSMesa alike. Loaded the other way
    round both work. The CPU build of torch has no triton, and then this imports nothing.
    """
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


_load_triton_before_mesa()


def load(family: str, instance: int = 0, split: str = "seen", mode: str = "arm", seed: int = 0,
         stream: str = "eval", **env_kwargs):
    """A FoldingEnv for one task instance (see tasks.env); imports the simulator on first use."""
    from tasks.env import FoldingEnv, TaskSpec
    return FoldingEnv(TaskSpec(family, instance, split, mode, seed, stream), **env_kwargs)
