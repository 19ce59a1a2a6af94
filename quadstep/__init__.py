"""quadstep: a four-legged creature learns, by evolution, to walk to a goal over a step.

CPG (Matsuoka oscillators) + ANN (7-16-16 sigmoid) + GA (evosax), simulated in
MuJoCo MJX; a whole generation is one compiled call.  Importing the package is
cheap and does not import jax, so that ``quadstep.devices`` can still configure
XLA's CPU devices first.
"""

__version__ = "0.1.0"
