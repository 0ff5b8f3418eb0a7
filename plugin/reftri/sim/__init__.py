"""reftri.sim"""
