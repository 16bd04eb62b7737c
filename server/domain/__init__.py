"""Clinical rules with no web and no database of their own: fit, checklists, protocols, audit.

Used by crud and the layers above; imports only the controller's facts, the schemas and db models.
"""
