"""``trackerd batch``: many recordings x configurations x seeds, each one task that runs exactly
what ``trackerd track`` runs (:func:`trackerd.track.offline.track_with_options`), scheduled by Ray
on this machine or on a cluster (docs/batch.md).

- :mod:`trackerd.batch.plan`: the (recording, configuration, seed) tasks, their keys and where
  their results lie; which of them are finished.
- :mod:`trackerd.batch.runner`: runs tasks through Ray (or in this process), retries a failed one
  once, shows progress, stops cleanly on Ctrl-C.
- :mod:`trackerd.batch.task`: what one task does on a worker.
- :mod:`trackerd.batch.summary`: the per-recording table (JSON and Markdown).

Nothing here imports Ray at module level: the planner and the summary work without it, and the
daemon never imports this package.
"""
