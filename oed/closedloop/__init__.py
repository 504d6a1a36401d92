"""The online experiment (section 5), plan -> measure -> estimate -> re-plan: the true system
(`simulator`), its samples and their information (`measurements`), the estimator (`estimator`), the
strategy interface and the record of a segment (`strategy`), the loop (`loop`), the case's ``[online]``
table and the assembly of an `Experiment` (`experiment`), and ``oed online``'s run folder (`online_run`).

Not named ``oed.online``: that is the function `oed.online`, which a subpackage of that name would
shadow once imported."""
