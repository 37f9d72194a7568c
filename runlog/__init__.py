"""What a run leaves on disk: writing (:mod:`runlog.write`), strict reading
(:mod:`runlog.read`), the summary (:mod:`runlog.summary`), planner tasks as task records
(:mod:`runlog.tasks`) and the per-agent summary table (:mod:`runlog.table`)."""
