"""Evaluation harness: policy variants x suite tasks x seeded episodes.

Modules, one job each:
  adapter    env observation <-> model ``Observation``; action (un)normalization and cutting
  wilson     95 % Wilson score intervals
  variants   the paper's Table IV rows as named ``TempoFitConfig`` s
  harness    run variants over N seeded episodes per task (same seeds for every variant)
  report     per-task markdown table, JSON, bar plot
  search     training-free search over layer subsets / β / C on validation seeds
  gif        one episode's frames -> GIF
  bundle     the trained policy directory (params + configs + norm stats) -> loaded policy
  demo       ``main()``: the README's default job (bundled policy with / without TempoFit)
"""
