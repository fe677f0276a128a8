"""The paper's baseline networks (PyTorch; imported only when used).

- `e2t.models.tds`: the Time-Depth Separable convolutional network (emg2pose's TDS) and
  a `Regressor` for the benchmark tasks of `e2t.tasks`.
"""
