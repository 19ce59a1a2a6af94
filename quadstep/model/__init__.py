"""The model, written once: the world (MJCF), the terrains, the CPG (eqs 1-5), the ANN
(eqs 6-8), the controller, the fitness (eq 9), the episode rules, the episode's starts and
keys, and the one step every engine runs (``step.Model``)."""
