"""Line extraction from 2D laser scans: WSAC, with SMSM and IEPF baselines."""
