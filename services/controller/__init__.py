"""services/controller"""
