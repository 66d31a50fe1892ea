"""The campaign service: :class:`~ccert.service.campaigns.service.CampaignService` and the
modules of its concepts (create, precompute, records, decisions; see its module docstring)."""

from .inputs import MAX_CONTROLLERS
from .service import CampaignService

__all__ = ["MAX_CONTROLLERS", "CampaignService"]
