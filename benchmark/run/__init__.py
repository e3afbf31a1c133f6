"""The running wing of the benchmark: evaluate a policy on task instances and store what happened.

- options.py: what `bench run` accepts, checked before anything runs (RunOptions, RunError, RunStopped)
- provenance.py: the configuration and its hash, code and package versions
- plan.py: the episode list of a run (jobs), each episode planned once
- episode.py: one episode, a pure function of its task spec, policy and oracle reference
- executors.py: where episodes run (this process, local worker processes, Ray)
- scheduler.py: references first, crash-isolating retries, episode claims; progress.py: the progress bar
- store.py: the crash-safe SQLite store of a run folder and the shared reference cache
- results.py: the summary of a run (via benchmark.report.summary) and the table `bench run` prints
- runner.py: `bench run` itself, tying these together
- capacity.py: parameters, FLOPs and latency of a torch policy

Nothing here imports training code or datasets (tests/test_layering.py).
"""
