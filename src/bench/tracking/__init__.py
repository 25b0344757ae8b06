"""What MLflow holds and how runs are found again: the client and the logged config and results
(store.py), tracking URIs and links (uris.py), the code a run ran (provenance.py), its datasets
and logged model (lineage.py), and the runs a report or a sweep selects (selection.py)."""
