"""Learning on the robot and moving simulator knowledge to it.

- :mod:`transfer.pilco`: the PILCO learner (policies, losses, propagation, policy search).
- :mod:`transfer.study`: the transfer study engine (study YAML → every setup on source and target →
  results directory); ``load_study`` and ``run_study`` are its entry points.
- :mod:`transfer.report`: Table I and its statistics; :mod:`transfer.plots`: the figures.
- :mod:`transfer.cli`: the ``swimgait`` command.

Nothing is imported here, so ``swimgait --help`` stays fast.
"""
