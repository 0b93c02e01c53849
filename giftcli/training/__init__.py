"""Training of the GIFT, GIFT-R and VCNN descriptors (``gift train``)."""
