"""The paper's study (Flash & Hogan point-to-point reaches: AAC vs CTC vs CTC/MJ)."""
