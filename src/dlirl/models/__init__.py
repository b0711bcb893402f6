"""Models: the DLIRL successor-feature networks, the localized LSTM, policies and model files."""
