"""operation_site."""
