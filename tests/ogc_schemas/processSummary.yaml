# processSummary.yaml (OGC 18-062r2), with jobControlOptions.yaml and transmissionMode.yaml
allOf:
  - $ref: "descriptionType.yaml"
  - type: object
    required: [id, version]
    properties:
      id: {type: string}
      version: {type: string}
      jobControlOptions:
        type: array
        items: {type: string, enum: [sync-execute, async-execute, dismiss]}
      outputTransmission:
        type: array
        items: {type: string, enum: [value, reference]}
      links:
        type: array
        items: {$ref: "link.yaml"}
