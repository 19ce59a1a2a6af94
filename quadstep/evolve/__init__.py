"""Evolution: the GAs (``strategies``), the compiled generation (``generation``), R runs'
generations vmapped (``sweep``) and a terrain that rises stage by stage (``curriculum``)."""
