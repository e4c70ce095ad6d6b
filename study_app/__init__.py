"""study_app"""
