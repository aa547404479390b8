"""Monte Carlo campaigns: many seeded matches of missions x guidance variants, on a process pool or Dask, with
durable per-match results, tables (Parquet) and a generated report.

    sitl-peg campaign missions/campaigns/thesis_one_vs_one.toml [--resume] [--dask local:2]
    sitl-peg campaign report campaign_results/thesis_one_vs_one

Modules: :mod:`~sitl_peg.campaign.spec` (the campaign file), :mod:`~sitl_peg.campaign.collect` (the run sink that
builds the rows), :mod:`~sitl_peg.campaign.worker` (one match), :mod:`~sitl_peg.campaign.executors`,
:mod:`~sitl_peg.campaign.runner`, :mod:`~sitl_peg.campaign.results`, :mod:`~sitl_peg.campaign.report`,
:mod:`~sitl_peg.campaign.cli`.
"""
