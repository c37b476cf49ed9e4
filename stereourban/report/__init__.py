"""What happened, for people: the ledger as a table (inspect.py), the HTML report (site.py), its
pictures (figures.py), its templates (templates/), and a clip in 3D as a Rerun recording (view.py)."""
