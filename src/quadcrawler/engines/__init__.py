"""The engines: simulated machines behind one protocol.

* ``interface.py``: what every engine implements
  (:class:`~quadcrawler.engines.interface.Engine`: ``reset``, ``write`` a command,
  ``advance`` one period, ``read`` the sensor samples, ``truth`` for scoring), the
  command, options and truth records, what an engine asks of a fault injector
  (:class:`~quadcrawler.engines.interface.FaultSource`) and the parts the two
  engines share (:class:`~quadcrawler.engines.interface.SampledEngine`);
* ``factory.py``: :func:`~quadcrawler.engines.factory.open_engine` and
  :func:`~quadcrawler.engines.factory.simulate_engine`, the one place that picks an
  engine by name;
* ``result.py``: :class:`~quadcrawler.engines.result.SimulationResult`, the open-loop run
  both engines return;
* ``kinematic/``: the paper's model integrated (the simulator of ``simulate``, its
  NumPy reference, the stepped engine of the closed loop,
  :class:`~quadcrawler.engines.kinematic.stepped.KinematicEngine`);
* ``mujoco/``: the independent multibody plant (MJCF model, ground, track-soil
  shear contact, oil drive, open- and closed-loop runs, rendering; its engine
  :class:`~quadcrawler.engines.mujoco.closed_loop.MujocoEngine`).

A new engine is one module tree beside these two that implements the protocol of
``interface.py`` and is named in ``factory.py``. Nothing is imported here: the
engines load numba or mujoco when first used.
"""
