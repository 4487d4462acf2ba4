"""The paper's experiments through the real system (``steerposer eval``).

- :mod:`heldout`     the evaluation's own phrasings and scene seeds, and the check that
                     no prompt, dataset, test or benchmark of the project uses them
- :mod:`plan`        what runs: paired designs (sweep over alpha; users x conditions),
                     compliance targets, the rotated copies of the scene
- :mod:`stack`       the services an experiment needs, started if missing; the concept
                     vector and the reference users' learned alpha
- :mod:`runner`      TaskRequested out, EpisodeClosed back, everything read back from the
                     event log; one row of runs.parquet per episode
- :mod:`failures`    paper Table I: one failure class per failed run, code signals
- :mod:`metrics`     rates with Wilson intervals, summaries per alpha / user / condition
- :mod:`table2`      paper Table II, Fig. 7, Fig. 8 from the calibrator, llm_steer, the log
- :mod:`plots`       the PNG figures
- :mod:`report`      report.md (+ summary.json) as a pure function of the results folder
- :mod:`experiments` one run start to finish, and rebuilding a report from a folder
"""
