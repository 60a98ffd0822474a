"""Raw egocentric recordings (RGBD + HaMeR + CoTracker + SLAM) to LeRobotDataset (paper section III-A)."""
