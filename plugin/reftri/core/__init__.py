"""reftri.core"""
