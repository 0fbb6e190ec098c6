"""World Models with an MDN-DNC: the library shared by the five stage scripts, and its programs.

The stage scripts at the top of the repository (thesis 3.1.1-3.1.5) stay thin; what they share lives
here in packages by concern, each importing only from those below it:

    core       errors, settings, tags, artefacts, records, layout, executors, logs, media, plots, ...
    data       rollouts on disk, the random policy, the Vision's frames and the Model's episodes (3.1.1, 3.3.1)
    vision     the ConvVAE and Pommerman's dense VAE and AE, and their files (3.1.2, 4.3.1.2)
    memory     the MDN-RNN with an LSTM or a DNC, and its sampler (3.1.3, 3.2.3)
    control    CMA-ES, the controller, the agent and the dream it trains in (3.1.4)
    pommerman  Pommerman's team of two controllers (3.1.4.3, 4.3.1.4-5)

Beside them, the programs (`python -m worldmodels.NAME`): `run`, `tags`, `dream_check`,
`dnc_vs_lstm`, `state_reconstruction` and `toys`.
"""

__version__ = "0.1.0"
