"""cavftc: collaborative fault-tolerant control of connected autonomous vehicles at a non-signalized intersection.

The simulator and the PettingZoo environment are :mod:`cavenv`.  Under this name live the decision laws
(:mod:`cavftc.controllers`), learning (:mod:`cavftc.training`), evaluation and the ``cavftc`` command line
(:mod:`cavftc.eval`) and the YAML presets (:mod:`cavftc.configs`, found by :func:`cavftc.presets.preset_path`).
In the checkout these are the top-level folders ``controllers/``, ``training/``, ``eval/`` and ``configs/``
(``pyproject.toml`` maps them under this name).
"""
