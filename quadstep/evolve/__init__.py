"""Evolution: the GAs (``strategies``), the compiled generation (``generation``) and R runs'
generations vmapped (``sweep``)."""
