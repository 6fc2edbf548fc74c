"""``trackerd batch``: many recordings x configurations x seeds, each one task that runs exactly
what ``trackerd track`` runs (:func:`trackerd.track.offline.track_with_options`), on worker
processes of this machine or as Ray tasks on this machine or a cluster (docs/batch.md).

- :mod:`trackerd.batch.plan`: the (recording, configuration, seed) tasks, their keys and where
  their results lie; which of them are finished; the atomic writes of results.
- :mod:`trackerd.batch.runner`: the runners' contract (one retry, progress, Ctrl-C) and the choice
  of backend; :mod:`trackerd.batch.local` (a pool of worker processes) and
  :mod:`trackerd.batch.ray_runner` (Ray) carry it out.
- :mod:`trackerd.batch.task`: what one task does on a worker.
- :mod:`trackerd.batch.execute`: a plan run through a runner, each result stored as it comes.
- :mod:`trackerd.batch.summary`: the per-recording table (JSON and Markdown).

Nothing here imports Ray at module level (only :mod:`trackerd.batch.ray_runner` uses it), and the
daemon never imports this package.
"""
