# process.yaml (OGC 18-062r2, /req/ogc-process-description/json-encoding), with
# inputDescription.yaml and outputDescription.yaml
allOf:
  - $ref: "processSummary.yaml"
  - type: object
    properties:
      inputs:
        additionalProperties:
          allOf:
            - $ref: "descriptionType.yaml"
            - type: object
              required: [schema]
              properties:
                minOccurs: {type: integer}
                maxOccurs:
                  oneOf:
                    - {type: integer}
                    - {type: string, enum: [unbounded]}
                schema: {$ref: "schema.yaml"}
      outputs:
        additionalProperties:
          allOf:
            - $ref: "descriptionType.yaml"
            - type: object
              required: [schema]
              properties:
                schema: {$ref: "schema.yaml"}
