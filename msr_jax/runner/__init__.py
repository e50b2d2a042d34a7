"""What runs a training run around the agents' jitted chunks, and only does I/O.

- `loop`: the Python loop over the chunks (`run`), the final evaluation, the summary.
- `config`: `RunConfig`, how a run goes (seeds, run dir, evaluation, checkpoints).
- `devices`: meshes and shardings over the devices, the seed and env layouts, device tags.
- `rundir`, `checkpoint`, `progress`, `logger`, `compile_cache`, `distributed`: the run dir
  and its lock and CSV logs, checkpoints, the progress shown, TensorBoard / W&B scalars,
  JAX's persistent compile cache, several processes as one run.
- `jsonable`: dataclasses and numpy values as the JSON the run dir's files hold.

Nothing is imported here: `msr_jax.experiment` takes `config` and `devices` without the loop.
"""
