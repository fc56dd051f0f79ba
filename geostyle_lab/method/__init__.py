"""The method apart from the run: the objective's terms and weights (:mod:`.objective`) and the
optimizers (:mod:`.optim`), docs/method.md §8."""
