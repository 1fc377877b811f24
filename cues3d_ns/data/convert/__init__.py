"""Converters from the datasets' raw layouts (ScanNet, Replica, ScanNet++) to a nerfstudio scene folder."""
