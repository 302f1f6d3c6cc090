"""services/launcher"""
