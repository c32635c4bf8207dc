"""Result analysis for evaluations written by ``python -m sb3_dacmp.evaluate --json`` or the
training command: why episodes failed (``python -m sb3_dacmp.analysis.failures``), two
evaluations compared on their shared episodes (``...analysis.paired``) and one configuration's
mean and spread over seeds (``...analysis.seeds``)."""
