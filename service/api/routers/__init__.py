"""Thin routers: they translate HTTP to the service layer (ccert.service.campaigns)."""
