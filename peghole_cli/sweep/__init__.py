"""Monte-Carlo sweeps: many trials of the pipeline over placements and varied config keys.

`spec` plans and validates the trials, `executors` runs them (local processes or Ray), `trial`
is what a worker does for one trial, `report` writes trials.csv, summary.json and the plots,
`driver` ties them together (``peghole sweep``).
"""
