"""A static HTML board over evaluation and experiment outputs (``diffplan board``)."""
