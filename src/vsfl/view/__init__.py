"""`vsfl view`: a local web app, offline, for looking at pools, suites, levels, runs and sweeps.

* `levels`  level collections (pools, suites, level files, a run's pool and buffer levels) and
  what is known of each level (random-policy success, solvability, VLM score, its source)
* `runs`    run folders (training curves, zero-shot evaluations, heat maps, the buffer record)
  and sweeps
* `replays` click-plan and policy replays on the pymunk reference, as frames and GIFs
* `app`     what the command-line arguments name, and the JSON API
* `server`  the HTTP server on 127.0.0.1 and the static page (``static/``: HTML, JS, CSS)

docs/view.md describes the pages.
"""
