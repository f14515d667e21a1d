"""``TownConfig``: every layout setting of the synthetic town, validated (pydantic)."""

from pydantic import BaseModel, ConfigDict, Field


class TownConfig(BaseModel):
    """Layout of the synthetic town. Lengths in metres; (low, high) pairs are uniform ranges."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    blocks_x: int = Field(4, ge=1, description='blocks west to east')
    blocks_y: int = Field(3, ge=1, description='blocks south to north')
    block_size_m: tuple[float, float] = (80.0, 96.0)
    node_jitter_m: float = Field(2.5, ge=0, description='intersection position noise')
    lanes_per_direction: int = Field(1, ge=1, description='on ordinary streets')
    avenue_lanes_per_direction: int = Field(2, ge=1)
    avenue_rows: tuple[int, ...] = Field((1,), description='grid rows j of west-east avenues')
    avenue_columns: tuple[int, ...] = Field((), description='grid columns i of avenues')
    lane_width_m: float = Field(3.5, gt=0)
    parking_width_m: float = Field(2.3, ge=0)
    sidewalk_width_m: float = Field(2.5, gt=0)
    curb_height_m: float = Field(0.15, ge=0)
    setback_m: tuple[float, float] = (0.3, 3.0)
    frontage_m: tuple[float, float] = (9.0, 26.0)
    lot_gap_m: tuple[float, float] = (0.0, 4.0)
    building_depth_m: tuple[float, float] = (9.0, 20.0)
    building_height_m: tuple[float, float] = (5.0, 20.0)
    garden_probability: float = Field(0.18, ge=0, le=1)
    open_lot_probability: float = Field(0.07, ge=0, le=1)
    street_tree_probability: float = Field(0.85, ge=0, le=1,
                                           description='share of tree-lined street sides')
    street_tree_spacing_m: tuple[float, float] = (6.0, 10.0)
    parked_car_probability: tuple[float, float] = (0.3, 0.75)
    furniture_spacing_m: float = Field(12.0, gt=0, description='bins, signs, bollards')
    front_boundary_probability: float = Field(0.5, ge=0, le=1,
                                              description='fence, wall or hedge at a yard')
    side_boundary_probability: float = Field(0.6, ge=0, le=1,
                                             description='fence, wall or hedge between lots')
    backyard_tree_probability: float = Field(0.5, ge=0, le=1)
    pole_spacing_m: tuple[float, float] = (25.0, 40.0)
    outskirts_tree_density_per_km2: float = Field(3500.0, ge=0)
    terrain_amplitude_m: float = Field(1.2, ge=0, description='peak-to-peak of the swells')
    terrain_wavelength_m: tuple[float, float] = (150.0, 400.0)
    ripple_amplitude_m: float = Field(0.2, ge=0, description='peak-to-peak of short waves')
    ripple_wavelength_m: tuple[float, float] = (30.0, 70.0)
    margin_m: float = Field(140.0, gt=0, description='ground beyond the outer streets')
    ground_resolution_m: float = Field(2.0, gt=0, description='ground mesh cell')
    texture_resolution_m: float = Field(0.25, gt=0, description='ground reflectivity cell')
