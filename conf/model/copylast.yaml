# The zero line: x̂_t = x_{t-1}. Nothing to train.
_target_: models.copylast.CopyLast
