"""Studies built on the simulation levels: ``reproduce`` (the paper's history-length study),
``scale`` (swarm sizes), ``calibrate`` (the well-mixed levels' observation model), ``compare``
(the three levels on one scenario) and ``tradeoff`` (the history-length trade-off from the
ODE). ``common`` holds what they share. Importing this package imports none of them."""
