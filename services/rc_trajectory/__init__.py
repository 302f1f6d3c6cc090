"""services/rc_trajectory"""
