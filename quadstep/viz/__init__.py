"""Pictures of a run: plots (matplotlib) and videos (MuJoCo's offscreen renderer)."""
