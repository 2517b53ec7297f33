//! What a synthetic house is made of: room kinds and the objects they hold.
//!
//! The names here are the words instructions use, so they are plain English a word-level
//! tokenizer splits cleanly. Every object name is unique across the catalogue: an object's
//! index is its type, and its type vector in the features is what an agent grounds the word to.

/// The kinds of room a house is built from. The order is fixed: a kind's index selects its
/// type vector, so reordering would change every dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum RoomKind {
    LivingRoom,
    Kitchen,
    Bedroom,
    Bathroom,
    DiningRoom,
    Office,
    Hallway,
    LaundryRoom,
    Closet,
    FamilyRoom,
    Entryway,
}

impl RoomKind {
    pub(crate) const ALL: [RoomKind; 11] = [
        RoomKind::LivingRoom,
        RoomKind::Kitchen,
        RoomKind::Bedroom,
        RoomKind::Bathroom,
        RoomKind::DiningRoom,
        RoomKind::Office,
        RoomKind::Hallway,
        RoomKind::LaundryRoom,
        RoomKind::Closet,
        RoomKind::FamilyRoom,
        RoomKind::Entryway,
    ];

    pub(crate) fn index(self) -> usize {
        self as usize
    }

    /// The words an instruction uses for the room.
    pub(crate) fn name(self) -> &'static str {
        match self {
            RoomKind::LivingRoom => "living room",
            RoomKind::Kitchen => "kitchen",
            RoomKind::Bedroom => "bedroom",
            RoomKind::Bathroom => "bathroom",
            RoomKind::DiningRoom => "dining room",
            RoomKind::Office => "office",
            RoomKind::Hallway => "hallway",
            RoomKind::LaundryRoom => "laundry room",
            RoomKind::Closet => "closet",
            RoomKind::FamilyRoom => "family room",
            RoomKind::Entryway => "entryway",
        }
    }

    /// Objects typical of the room; a viewpoint in it takes one of these as its landmark
    /// before falling back on [`GENERIC_OBJECTS`], so "the fridge" also hints "the kitchen".
    pub(crate) fn objects(self) -> &'static [&'static str] {
        match self {
            RoomKind::LivingRoom => &[
                "sofa",
                "armchair",
                "fireplace",
                "television",
                "coffee table",
                "floor lamp",
                "bookcase",
            ],
            RoomKind::Kitchen => &[
                "fridge",
                "stove",
                "oven",
                "microwave",
                "kitchen island",
                "dishwasher",
                "kitchen sink",
            ],
            RoomKind::Bedroom => &[
                "bed",
                "dresser",
                "wardrobe",
                "nightstand",
                "vanity",
                "crib",
                "bunk bed",
            ],
            RoomKind::Bathroom => &["bathtub", "shower", "toilet", "bathroom sink", "towel rack"],
            RoomKind::DiningRoom => &["dining table", "china cabinet", "chandelier", "sideboard"],
            RoomKind::Office => &["desk", "computer", "bookshelf", "filing cabinet", "printer"],
            RoomKind::Hallway => &[
                "coat rack",
                "console table",
                "shoe rack",
                "grandfather clock",
            ],
            RoomKind::LaundryRoom => &[
                "washing machine",
                "dryer",
                "ironing board",
                "laundry basket",
            ],
            RoomKind::Closet => &["storage shelf", "vacuum cleaner", "hanging clothes"],
            RoomKind::FamilyRoom => &["pool table", "piano", "bean bag", "aquarium"],
            RoomKind::Entryway => &["front door", "umbrella stand", "bench", "doormat"],
        }
    }
}

/// Objects any room may hold, used once a room's own objects are taken.
pub(crate) const GENERIC_OBJECTS: &[&str] = &[
    "plant",
    "painting",
    "window",
    "rug",
    "wall clock",
    "mirror",
    "vase",
    "chair",
    "statue",
    "lamp",
    "poster",
    "radiator",
    "trash can",
    "fan",
    "cabinet",
    "stool",
];

/// Every object name, room objects in [`RoomKind::ALL`] order and then the generic ones; an
/// object's type is its index here.
pub(crate) fn object_names() -> Vec<&'static str> {
    RoomKind::ALL
        .iter()
        .flat_map(|k| k.objects().iter().copied())
        .chain(GENERIC_OBJECTS.iter().copied())
        .collect()
}

/// The type index of an object name (a linear scan: the catalogue has under a hundred names).
pub(crate) fn object_index(names: &[&str], name: &str) -> usize {
    names
        .iter()
        .position(|n| *n == name)
        .expect("object names come from the catalogue")
}
