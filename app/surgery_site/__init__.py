"""surgery_site."""
