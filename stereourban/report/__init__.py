"""What happened, for people: the ledger as a table (inspect.py), the HTML report (site.py), its
pictures (figures.py) and its templates (templates/)."""
