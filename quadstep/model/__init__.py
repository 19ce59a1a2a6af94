"""The model core: world, CPG, ANN, controller, fitness, episodes, evolution, config, engines."""
