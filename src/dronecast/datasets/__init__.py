"""Datasets: FRED roots, and real box-track datasets imported into FRED's layout."""
