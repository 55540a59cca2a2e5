"""A 0-D component-level model (CLM) of the double-bypass variable cycle engine, by the
intercomponent volume method: ``[plant.engine] model = "clm"``. See docs/clm.md.

- :mod:`~nodes.plant.clm.design`: parameters and the design-point cycle;
- :mod:`~nodes.plant.clm.tables`: pyCycle's component maps, scaled and resampled;
- :mod:`~nodes.plant.clm.model`: the state equations;
- :mod:`~nodes.plant.clm.engine`: the plant's engine;
- :mod:`~nodes.plant.clm.linearise`: the linearisation and its comparison with eq. 45;
- :mod:`~nodes.plant.clm.fit`: the offline fit of the free parameters (fit.json).
"""
