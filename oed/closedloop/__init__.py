"""The online experiment (section 5), plan -> measure -> estimate -> re-plan: the true system
(`simulator`), its samples and their information (`measurements`), the estimator (`estimator`), what a
strategy decides (`strategy`) and its basin rule (`basin`), the loop's stages (`stages`: measure,
estimate, re-plan), the loop itself (`loop`), the records it keeps (`records`: of each segment; `state`:
its checkpoint and result), the case's ``[online]`` table and the assembly of an `Experiment`
(`experiment`), and ``oed online``'s run folder (`online_run`).

Not named ``oed.online``: that is the function `oed.online`, which a subpackage of that name would
shadow once imported."""
