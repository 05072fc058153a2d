"""The transport robot agent and its navigation stack."""
