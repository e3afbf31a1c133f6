"""Imports `tasks` first: it chooses the headless GL back end (EGL) before MuJoCo loads."""
import tasks  # noqa: F401
