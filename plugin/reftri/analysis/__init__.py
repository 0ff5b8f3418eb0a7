"""reftri.analysis"""
