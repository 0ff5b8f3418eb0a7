"""reftri.viz"""
