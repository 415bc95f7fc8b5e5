"""The application: the paper's experiment protocol over the model (:mod:`tacpromp_torch`) and
the simulated world (:mod:`sim`). The only layer that knows both, and the configs (``conf/``).

- :mod:`tacpromp_app.command`    what the commands share: a config or data error is one line, exit 2
- :mod:`tacpromp_app.config`     the typed config schema, its validation, building the model
- :mod:`tacpromp_app.datasets`   simulated datasets recorded once and cached; a user's own
- :mod:`tacpromp_app.evaluation` condition, execute and score test demos (eqs. 10-12)
- :mod:`tacpromp_app.figures`    figures like the paper's (Figs. 4-6, 8)
- :mod:`tacpromp_app.report`     results.json, results.md, figures into files and TensorBoard
- :mod:`tacpromp_app.train`      ``train(cfg)``: one experiment end to end
- :mod:`tacpromp_app.infer`      ``infer(cfg)``: the motion for a desired tactile response
- :mod:`tacpromp_app.record`     ``python -m tacpromp_app.record +exp=hardness``: record the datasets
"""
