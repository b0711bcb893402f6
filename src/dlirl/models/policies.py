"""The policies of the trained models, each beside its model (dlirl.models.dlirl,
dlirl.models.localized, dlirl.models.idm); kept here as one import for users."""

from dlirl.models.dlirl import DlirlPolicy, sample_bins
from dlirl.models.idm import IDMPolicy
from dlirl.models.localized import LocalizedPolicy
from dlirl.models.policy import EnsemblePolicy
from dlirl.models.transform import check_states

__all__ = ["DlirlPolicy", "EnsemblePolicy", "IDMPolicy", "LocalizedPolicy", "check_states", "sample_bins"]
