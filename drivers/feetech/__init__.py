"""feetech bus driver."""
