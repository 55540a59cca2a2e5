"""The plant's engine as an FMU (FMI 2.0 / 3.0 co-simulation, through fmpy).

- :mod:`nodes.plant.fmu.mapping`: ``[plant.engine] model = "fmu"``: the mapping and its checks.
- :mod:`nodes.plant.fmu.engine`: :class:`~nodes.plant.fmu.engine.FmuEngine`, an
  :class:`nodes.plant.engine.EngineModel` that steps an FMU.
- :mod:`nodes.plant.fmu.build`: ``rig fmu build``: the eq. 45 engine (``engine_model.c`` and the
  FMI 2 / FMI 3 wrappers beside it) compiled into ``build/engine.fmu``.

fmpy is the optional extra ``fmi`` (``pip install -e '.[fmi]'``); only the last two import it.
"""
