"""Registration: object alignment on the anchor frame, masks, one-frame estimates."""
