"""services/monitor"""
