"""Studies that reproduce and extend the published HP-code results (``hpjax study NAME``)."""
